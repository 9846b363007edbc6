"""The service's peak memory while it serves the thesis preset's experiment recording.

Not a test: prints figures and writes JSON (default benchmarks/results/bench_recording_memory.json).

    .venv/bin/python benchmarks/bench_recording_memory.py [--episodes 200] [--steps 200] [--data-dir DIR] \\
        [--duckdb-memory-limit 1GiB]

Running the thesis preset takes hours, so its database is filled instead: a `sanex serve
--workers 0` takes the preset's experiment (3 variants x 5 seeds, 200 episodes x 200 steps by
default; ``--episodes``/``--steps`` shrink it for a smoke run) and stops; then every run is
claimed, its episodes stored and its attempt ended through the service's job manager
(``JobManager.claim``, ``store_episode``, ``finish``: what it does with a worker's episodes),
with synthetic trajectories inside the joint limits and, per variant, the checkpoint a real
one-episode run of that variant wrote (so the autoencoder's encoder loads as it would). A
fresh `sanex serve --workers 0` on that file then streams ``GET
/experiments/{id}/recording.rrd`` to this process, which counts the bytes and drops them.
Figures: the bytes streamed, the time it took, and the service process's resident memory: at
rest before the download and its peak (VmHWM of /proc, Linux) at the end, with DuckDB's
memory cap as the service reports it (``--duckdb-memory-limit`` sets another).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_protocol import SANEX, free_port, peak_rss_mib, wait_until_up  # noqa: E402
from engine.config import JOINT_LIMITS_DEG, ExperimentConfig  # noqa: E402
from engine.records import EpisodeResult, control_table, pairs_table  # noqa: E402
from engine.runner import JobSpec, run_job  # noqa: E402
from service.client.presets import PRESETS  # noqa: E402
from service.jobs.manager import JobManager  # noqa: E402
from storage.catalog import Catalog  # noqa: E402
from storage.states import RunStatus  # noqa: E402
from workers.executors import LocalPoolExecutor  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
MIB = 1 << 20
LEASE_SECONDS = 3600.0  # the filling holds each run this long at most


def rss_mib(pid: int) -> float:
    """The resident set of a live process now (Linux: VmRSS in /proc/PID/status), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def serve(data_dir: Path, log: Path, options: list[str]) -> tuple[subprocess.Popen, httpx.Client]:
    port = free_port()
    command = [SANEX, "serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir)]
    command += ["--workers", "0", *options]
    with open(log, "ab") as log_file:
        proc = subprocess.Popen(
            command,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=None)
    wait_until_up(client, proc, log)
    return proc, client


def stop(proc: subprocess.Popen, client: httpx.Client) -> None:
    client.close()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def checkpoints(variants: list[str]) -> dict[str, tuple[bytes, int, str]]:
    """Per variant: the checkpoint of a real one-episode run, and the search's iterations and
    stop reason of its first pair (what a synthetic pair of that variant carries)."""
    out = {}
    for variant in variants:
        [result] = run_job(JobSpec("template", variant, ExperimentConfig(episodes=1, steps_per_episode=20, seed=1)))
        first = result.pairs.slice(0, 1).to_pylist()[0]
        out[variant] = (result.checkpoint, int(first["search_iterations"]), str(first["stop_reason"]))
    return out


def fill(jobs: JobManager, run, template: tuple[bytes, int, str], rng: np.random.Generator) -> int:
    """Store every episode of ``run`` (claimed by this process): a random walk of the joints
    inside their limits at the config's control rate, the action its velocity. Returns the rows."""
    config = ExperimentConfig(**run.config)
    claim = jobs.claim("bench")
    assert claim is not None and claim.run.id == run.id, "the runs are claimed in queue order"
    checkpoint, iterations, stop_reason = template
    m, per, dt = config.steps_per_episode, config.control_steps_per_decision, config.control_step_s
    limits = np.radians(JOINT_LIMITS_DEG)
    novelty = iterations > 0
    rows = 0
    for episode in range(config.episodes):
        velocity = rng.uniform(-config.velocity_limit, config.velocity_limit, (m, 1, 7)).repeat(per, axis=1)
        positions = np.clip(np.cumsum(velocity.reshape(m * per, 7) * dt, axis=0).reshape(m, per, 7), -limits, limits)
        last = positions[:, -1, :]
        states = np.hstack([last, velocity[:, -1, :]])
        actions = velocity[:, 0, :]
        ee = np.column_stack([0.5 * np.cos(last[:, 0]), 0.5 * np.sin(last[:, 0]), 0.6 + 0.2 * np.sin(last[:, 1])])
        log_density = rng.normal(-5.0, 1.0, m) if novelty else np.full(m, np.nan)
        pairs = pairs_table(
            run.id, episode, states, actions, ee, log_density, np.full(m, iterations), [stop_reason] * m
        )
        control = control_table(run.id, episode, episode * m * per * dt, dt, positions, velocity, velocity)
        jobs.store_episode(
            run.id, claim.attempt, EpisodeResult(episode, pairs, control, checkpoint, timings={"total": 1.0})
        )
        rows += control.num_rows
    assert jobs.finish(run.id, claim.attempt).status == RunStatus.SUCCEEDED
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, help="override the preset's episodes (a smoke run)")
    parser.add_argument("--steps", type=int, help="override the preset's steps_per_episode (a smoke run)")
    parser.add_argument("--data-dir", type=Path, help="keep the DuckDB file here (default: a temporary directory)")
    parser.add_argument("--duckdb-memory-limit", help="the service's DuckDB memory limit (default: its own default)")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_recording_memory.json")
    args = parser.parse_args(argv)
    options = ["--duckdb-memory-limit", args.duckdb_memory_limit] if args.duckdb_memory_limit else []

    body = json.loads(json.dumps(PRESETS["thesis"]))
    body["config"].update({k: v for k, v in (("episodes", args.episodes), ("steps_per_episode", args.steps)) if v})
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="sanex-recording-"))
    data_dir.mkdir(parents=True, exist_ok=True)
    log = data_dir / "serve.log"
    try:
        proc, client = serve(data_dir, log, options)
        try:
            experiment = client.post("/experiments", json={**body, "force": True}).raise_for_status().json()
        finally:
            stop(proc, client)

        start = time.monotonic()
        templates = checkpoints(body["variants"])
        catalog = Catalog(data_dir / "sanex.duckdb")
        rng = np.random.default_rng(1)
        try:
            jobs = JobManager(catalog, LocalPoolExecutor(0), lease_seconds=LEASE_SECONDS)  # never started
            runs = catalog.list_runs(experiment["id"])
            control_rows = sum(fill(jobs, run, templates[run.variant], rng) for run in runs)
        finally:
            catalog.close()
        fill_s = time.monotonic() - start
        print(f"stored {len(runs)} runs, {control_rows:,} control steps in {fill_s:.0f} s", flush=True)

        proc, client = serve(data_dir, log, options)
        try:
            memory_limit = client.get("/health").json().get("duckdb_memory_limit")
            at_rest = rss_mib(proc.pid)
            start = time.monotonic()
            streamed, pieces, sampled = 0, 0, at_rest
            with client.stream("GET", f"/experiments/{experiment['id']}/recording.rrd") as response:
                response.raise_for_status()
                for piece in response.iter_raw():
                    streamed += len(piece)
                    pieces += 1
                    sampled = max(sampled, rss_mib(proc.pid))
            download_s = time.monotonic() - start
            peak = peak_rss_mib(proc.pid)
        finally:
            stop(proc, client)
    finally:
        if args.data_dir is None:
            shutil.rmtree(data_dir, ignore_errors=True)

    config = ExperimentConfig(**body["config"])
    figures = {
        "runs": len(runs),
        "episodes": config.episodes,
        "steps_per_episode": config.steps_per_episode,
        "control_steps": control_rows,
        "duckdb_memory_limit": memory_limit,
        "fill_s": round(fill_s, 1),
        "recording_bytes": streamed,
        "recording_pieces": pieces,
        "download_s": round(download_s, 1),
        "service_rss_at_rest_mib": round(at_rest),
        "service_rss_sampled_max_mib": round(sampled),
        "service_peak_rss_mib": round(peak),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }
    print(
        f"thesis preset ({len(runs)} runs x {config.episodes} x {config.steps_per_episode}): recording "
        f"{streamed / MIB:,.0f} MiB in {pieces:,} pieces, {download_s:.0f} s; service RSS {at_rest:.0f} MiB "
        f"at rest, peak {peak:.0f} MiB (DuckDB memory limit {memory_limit})"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
