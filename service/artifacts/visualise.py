"""Recordings of what is stored, and live views of running runs (the rerun calls themselves
live in ``service.artifacts.recording``)."""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from engine.config import N_JOINTS, ExperimentConfig
from engine.density import gaussian_kde_log_density
from evaluation.data import RunData
from evaluation.fitted_encoders import fit_encoder, own_encoder
from evaluation.metrics import entropy_per_dimension
from evaluation.progress import episode_progress
from service.artifacts.recording import (
    CONTROL_BLOCK_ROWS,
    LiveRecording,
    RecordedRun,
    RunInfo,
    experiment_recording,
    run_recording,
)
from service.jobs.stored_evaluation import load_run
from storage.catalog import Catalog, RunRecord
from storage.states import TERMINAL

log = logging.getLogger("sanex.visualise")


def latent_view(data: RunData) -> tuple[np.ndarray, np.ndarray]:
    """The run's pairs compressed by its own encoder after its last episode (a PCA fitted on
    its data for strategies without one), and each code's log density under the codes of the
    last K episodes: the space and window its last search worked in."""
    c = data.episodes_available
    encoder = own_encoder(data, c) or fit_encoder("pca", data.data(c), data.config, seed=data.seed)
    codes = encoder.encode(data.pairs)
    window = codes[data.rows(max(0, c - data.config.kde_window_episodes)) :]
    return codes, gaussian_kde_log_density(codes, window, data.config.kde_bandwidth)


def episode_metrics(data: RunData, codes: np.ndarray, pairs: pa.Table) -> list[dict]:
    """Per episode, cumulative over episodes 0..e: entropy of the codes (mean over dimensions,
    Eq. 5.1), joint-grid cells and end-effector voxels; and the episode's mean |a| and mean log
    density of the chosen pairs under the search's KDE (novelty variants only)."""
    log_density = pairs.column("log_density").to_numpy(zero_copy_only=False)
    out = []
    for e in range(data.episodes_available):
        start, end = data.rows(e), data.rows(e + 1)
        entry = {
            "episode": e,
            "entropy_bits": float(np.mean(entropy_per_dimension(codes[:end]))),
            **episode_progress(data.pairs[:end, :N_JOINTS], data.ee[:end], data.pairs[start:end, 2 * N_JOINTS :]),
        }
        chosen = log_density[start:end].astype(float)
        if np.isfinite(chosen).any():
            entry["search_log_density"] = float(np.nanmean(chosen))
        out.append(entry)
    return out


def _run_parts(catalog: Catalog, run: RunRecord) -> RecordedRun:
    """What a recording of ``run`` needs: its pairs and what is computed from them in memory,
    its control steps (by far the most rows) as a DuckDB reader taken block by block."""
    config = ExperimentConfig(**run.config)
    pairs = catalog.pairs_table(run.id)
    data = load_run(catalog, run, pairs, commanded=False)
    codes, density = latent_view(data)
    return (
        RunInfo.from_config(run.id, run.variant, config, run.experiment_id),
        pairs,
        catalog.control_steps_reader(run.id, batch_rows=CONTROL_BLOCK_ROWS),
        codes,
        density,
        episode_metrics(data, codes, pairs),
    )


def run_rrd(catalog: Catalog, run: RunRecord, control_stride: int = 1) -> Iterator[bytes]:
    """A run's .rrd, streamed as it is built."""
    return run_recording(*_run_parts(catalog, run), control_stride=control_stride)


def experiment_rrd(
    catalog: Catalog, experiment_id: str, runs: list[RunRecord], control_stride: int = 1
) -> Iterator[bytes]:
    """An experiment's .rrd, streamed as it is built, reading one run at a time."""
    parts = (_run_parts(catalog, r) for r in runs)
    return experiment_recording(parts, experiment_id=experiment_id, control_stride=control_stride)


def free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


LIVE_BIND_IP = "127.0.0.1"  # a live stream asks for no token: it never listens beyond this host


class LiveHub:
    """One live recording per watched run, fed with each episode as it is stored; closed when
    the run ends. A listener of the job manager. Its gRPC servers listen on loopback only,
    whatever the service binds to: they cannot check the service's token."""

    def __init__(self, catalog: Catalog, bind_ip: str = LIVE_BIND_IP) -> None:
        self.catalog, self.bind_ip = catalog, bind_ip
        self._live: dict[str, LiveRecording] = {}
        self._lock = threading.Lock()

    def open(self, run: RunRecord) -> str:
        """The URL a viewer connects to; the recording holds every episode stored so far."""
        for run_id in list(self._live):  # runs that ended without the job manager hearing of it
            other = self.catalog.get_run(run_id)
            if other is None or other.status in TERMINAL:
                self.run_ended(run_id)
        with self._lock:
            live = self._live.get(run.id)
            if live is None:
                info = RunInfo.from_config(run.id, run.variant, ExperimentConfig(**run.config), run.experiment_id)
                live = LiveRecording(info, port=free_port(self.bind_ip), bind_ip=self.bind_ip)
                if run.episodes_done:
                    pairs = self.catalog.pairs_table(run.id)
                    # the control steps of the same episodes: the run may store another between the reads
                    last = pc.max(pairs.column("episode")).as_py()
                    live.log_episode(pairs, self.catalog.control_steps_table(run.id, episode_to=last))
                self._live[run.id] = live
            return live.url

    def episode_stored(self, run_id: str, pairs: pa.Table, control_steps: pa.Table) -> None:
        with self._lock:
            live = self._live.get(run_id)
            # an episode stored while open() read the tables is in the recording already
            if live is not None and not set(pairs.column("episode").to_pylist()) <= set(live.episodes_logged):
                try:
                    live.log_episode(pairs, control_steps)
                except Exception:  # a viewer's trouble never stops the run
                    log.exception("run %s: live recording failed", run_id)

    def run_ended(self, run_id: str) -> None:
        with self._lock:
            live = self._live.pop(run_id, None)
        if live is not None:
            live.close()

    def close(self) -> None:
        for run_id in list(self._live):
            self.run_ended(run_id)
