"""Rerun recordings of runs: the one module of the project that imports ``rerun`` (0.41).

What a recording holds, for a run logged under ``prefix`` ("" for a single-run file,
``<variant>/seed_<seed>/`` inside an experiment file)::

    {prefix}robot/lbr_iiwa/...              the KUKA iiwa of engine.env.urdf_file() (static meshes)
    {prefix}robot/tf_static                 the URDF's joint origins (static, named frames)
    {prefix}robot/mount                     static edge tf#/{prefix}robot -> {frames}lbr_iiwa_link_0
    {prefix}robot/joints/lbr_iiwa_joint_k   the joint transform at every control step (q1..q7)
    {prefix}end_effector/trail              Points3D, one per decision step, coloured by episode
    {prefix}actions/a1..a7                  Scalars, the chosen action per decision step (rad/s)
    {prefix}joints/jk/commanded             Scalars, the blended command v_k per control step (rad/s)
    {prefix}joints/jk/measured              Scalars, the measured dq_k per control step (rad/s)
    {prefix}latent/pairs                    Points3D (static), first three latent dims, coloured by density
    {prefix}metrics/<name>                  Scalars, one per episode

Timelines: ``sim_time`` (duration, seconds of simulated time: the control steps' ``t``, a
decision step at (episode*M + step) decision seconds, an episode's metrics at its end),
``step`` (sequence, global decision step episode*M + step) and ``episode`` (sequence).

Rerun 0.41 animates a URDF through *named* transform frames: the model's meshes live in frames
``lbr_iiwa_link_i`` and every joint update is a ``Transform3D`` with ``parent_frame`` and
``child_frame``. Those frames form their own tree, so each run links the robot's root frame to
the entity-path frame of ``{prefix}robot``; a 3D view with origin ``/`` (or the run's prefix)
then shows the robot together with the trail. In an experiment file each run gets its own frame
prefix, so several robots do not share (and fight over) one set of frame names.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.urdf as rru

from engine.env import urdf_file
from engine.records import EE, A, Q

APP_RUN = "sanex-run"
APP_EXPERIMENT = "sanex-experiment"
TIMELINES = ("sim_time", "step", "episode")
CONTROL_BLOCK_ROWS = 20_000  # control steps logged (and read from DuckDB) at a time: bounds the working memory
READ_BYTES = 1 << 20  # the largest piece a streamed recording is read in
N_JOINTS = len(Q)


@dataclass(frozen=True)
class RunInfo:
    """What a recording needs to know about a run besides its tables."""

    run_id: str
    variant: str
    seed: int
    steps_per_episode: int  # M
    control_steps_per_decision: int = 20
    control_step_s: float = 0.05
    experiment_id: str | None = None
    episodes: int | None = None  # N planned: fixes the episode colour scale (else a cyclic palette)

    @property
    def decision_step_s(self) -> float:
        return self.control_steps_per_decision * self.control_step_s

    @property
    def prefix(self) -> str:
        """Entity path prefix of this run inside an experiment recording (no slashes around)."""
        return f"{self.variant}/seed_{self.seed}"

    @classmethod
    def from_config(cls, run_id: str, variant: str, config, experiment_id: str | None = None) -> RunInfo:
        """From a ``engine.config.ExperimentConfig``."""
        return cls(
            run_id=run_id,
            variant=variant,
            seed=config.seed,
            steps_per_episode=config.steps_per_episode,
            control_steps_per_decision=config.control_steps_per_decision,
            control_step_s=config.control_step_s,
            experiment_id=experiment_id,
            episodes=config.episodes,
        )


ControlSteps = pa.Table | Iterable[pa.RecordBatch]  # one table, or its record batches as DuckDB reads them
RecordedRun = tuple[RunInfo, pa.Table, ControlSteps, "np.ndarray | None", "np.ndarray | None", "list[dict] | None"]


# ----------------------------------------------------------------------------- public API


def run_recording(
    run: RunInfo,
    pairs: pa.Table,
    control_steps: ControlSteps,
    latent: np.ndarray | None,
    latent_density: np.ndarray | None,
    episode_metrics: list[dict] | None = None,
    *,
    control_stride: int = 1,
) -> Iterator[bytes]:
    """One run as one valid .rrd file (entities at the root, blueprint included), its bytes
    yielded piece by piece as they are encoded (see ``_streamed``).

    ``pairs``: the run's pairs (engine.records), all episodes concatenated; ``control_steps``:
    its control steps, as one table or as record batches in any number (a DuckDB reader).
    ``latent``: (n, d) compressed pairs, ``latent_density``: (n,) their density (either may be
    None). ``episode_metrics``: [{"episode": e, "<name>": value, ...}, ...]."""

    def log(rec: rr.RecordingStream) -> Iterator[None]:
        rec.send_recording_name(f"{run.variant} seed {run.seed} ({run.run_id})")
        yield from _log_run(rec, run, pairs, control_steps, latent, latent_density, episode_metrics, "", control_stride)
        rec.send_blueprint(run_blueprint(""))

    return _streamed(APP_RUN, run.run_id, log)


def experiment_recording(
    runs: Iterable[RecordedRun], *, experiment_id: str | None = None, control_stride: int = 1
) -> Iterator[bytes]:
    """All runs in one .rrd, each under ``<variant>/seed_<seed>/``, side by side in a Grid,
    streamed as ``run_recording``. ``runs`` is taken one run at a time as the recording is
    built, so a lazy iterable holds no more than one run in memory. ``experiment_id``: the
    recording's id (default: the first run's experiment)."""

    def log(rec: rr.RecordingStream) -> Iterator[None]:
        rec.send_recording_name(f"experiment {recording_id}")
        prefixes: list[str] = []
        for run, pairs, control_steps, latent, density, metrics in runs:
            if run.prefix in prefixes:
                raise ValueError(f"two runs share the entity path prefix {run.prefix}")
            prefixes.append(run.prefix)
            yield from _log_run(rec, run, pairs, control_steps, latent, density, metrics, run.prefix, control_stride)
        if not prefixes:
            raise ValueError("an experiment recording needs at least one run")
        rec.send_blueprint(experiment_blueprint(prefixes))

    recording_id = experiment_id
    if recording_id is None:
        runs = list(runs)
        recording_id = (runs[0][0].experiment_id if runs else None) or "+".join(run[0].run_id for run in runs)
    return _streamed(APP_EXPERIMENT, recording_id, log)


def _log_run(
    rec: rr.RecordingStream,
    run: RunInfo,
    pairs: pa.Table,
    control_steps: ControlSteps,
    latent: np.ndarray | None,
    latent_density: np.ndarray | None,
    episode_metrics: list[dict] | None,
    prefix: str,
    control_stride: int,
) -> Iterator[None]:
    """Everything of one run into ``rec`` under ``prefix`` (the one per-run logging path),
    yielding after each block of logged data."""
    log_robot_model(rec, prefix)
    yield
    yield from _episode_blocks(rec, run, pairs, control_steps, prefix, control_stride)
    if latent is not None:
        log_latent(rec, latent, latent_density, prefix)
    if episode_metrics:
        log_metrics(rec, run, episode_metrics, prefix)
    yield


def log_robot_model(rec: rr.RecordingStream, prefix: str = "") -> None:
    """The URDF (static): meshes under ``{prefix}robot/lbr_iiwa``, joint origins, and the mount
    edge from the entity frame of ``{prefix}robot`` to the robot's root link frame."""
    tree = _urdf_tree(prefix)
    base = _path(prefix, "robot")
    chunks = []
    for chunk in tree.stream().to_chunks():
        path = chunk.entity_path
        # UrdfTree.from_file_path escapes a multi-part entity_path_prefix into one path part,
        # so the tree is loaded without one and its chunks are moved under the run here.
        chunks.append(chunk if path.startswith(base + "/") else chunk.with_entity_path(base + path))
    rec.send_chunks(chunks)
    root_frame = f"{_frame_prefix(prefix) or ''}{tree.root_link().name}"
    rec.log(
        _path(prefix, "robot/mount"), rr.Transform3D(parent_frame=f"tf#{base}", child_frame=root_frame), static=True
    )
    rec.log(_path(prefix, "") or "/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # PyBullet: z up


def append_episodes(
    rec: rr.RecordingStream,
    run: RunInfo,
    pairs: pa.Table,
    control_steps: ControlSteps,
    prefix: str = "",
    *,
    control_stride: int = 1,
) -> None:
    """The time-indexed data of some episodes (any number, in any order): the end-effector
    trail and the actions per decision step; the robot's joint transforms and the commanded and
    measured joint velocities per control step.

    Column-wise (``send_columns``): a fixed number of calls per block of rows, however long.
    ``LiveRecording.log_episode`` calls this for each stored episode. ``control_stride`` > 1
    keeps every stride-th control step of a decision step (always its last one), to thin
    very long runs; 1 (the default) keeps them all."""
    for _ in _episode_blocks(rec, run, pairs, control_steps, prefix, control_stride):
        pass


def _episode_blocks(
    rec: rr.RecordingStream,
    run: RunInfo,
    pairs: pa.Table,
    control_steps: ControlSteps,
    prefix: str,
    control_stride: int,
) -> Iterator[None]:
    """``append_episodes``, yielding after the pairs and after each block of control steps."""
    if control_stride < 1:
        raise ValueError("control_stride must be at least 1")
    if pairs.num_rows:
        episode = _ints(pairs, "episode")
        step = episode * run.steps_per_episode + _ints(pairs, "step")
        times = _time_columns(step * run.decision_step_s, step, episode)
        xyz = np.column_stack([_floats(pairs, c) for c in EE])
        rec.send_columns(
            _path(prefix, "end_effector/trail"),
            indexes=times,
            columns=rr.Points3D.columns(
                positions=xyz, colors=episode_colors(episode, run.episodes), radii=np.full(len(xyz), -3.0, np.float32)
            ),
        )
        for name in A:
            rec.send_columns(
                _path(prefix, f"actions/{name}"),
                indexes=times,
                columns=rr.Scalars.columns(scalars=_floats(pairs, name)),
            )
        yield
    joints = _revolute_joints(_urdf_tree(prefix))
    batches = control_steps.to_batches(CONTROL_BLOCK_ROWS) if isinstance(control_steps, pa.Table) else control_steps
    for batch in batches:  # blocks bound the SDK's temporary memory
        block = _thin(pa.Table.from_batches([batch]), run.control_steps_per_decision, control_stride)
        if not block.num_rows:
            continue
        episode = _ints(block, "episode")
        step = episode * run.steps_per_episode + _ints(block, "step")
        times = _time_columns(_floats(block, "t"), step, episode)
        for k, joint in enumerate(joints, start=1):
            rec.send_columns(
                _path(prefix, f"robot/joints/{joint.name}"),
                indexes=times,
                columns=joint.compute_transform_columns(_floats(block, f"q{k}"), clamp=False),
            )
            rec.send_columns(
                _path(prefix, f"joints/j{k}/commanded"),
                indexes=times,
                columns=rr.Scalars.columns(scalars=_floats(block, f"v{k}")),
            )
            rec.send_columns(
                _path(prefix, f"joints/j{k}/measured"),
                indexes=times,
                columns=rr.Scalars.columns(scalars=_floats(block, f"dq{k}")),
            )
        yield


def log_latent(rec: rr.RecordingStream, latent: np.ndarray, density: np.ndarray | None, prefix: str = "") -> None:
    """The compressed pairs' first three dims (zero-padded if fewer) as static 3D points,
    coloured by density (log scale where all densities are positive)."""
    latent = np.asarray(latent, dtype=np.float64)
    if latent.ndim != 2:
        raise ValueError(f"latent must be (n, d), got shape {latent.shape}")
    xyz = np.zeros((len(latent), 3))
    xyz[:, : min(3, latent.shape[1])] = latent[:, :3]
    colors = None
    if density is not None:
        density = np.asarray(density, dtype=np.float64).ravel()
        if len(density) != len(latent):
            raise ValueError(f"{len(density)} densities for {len(latent)} latent points")
        colors = density_colors(density)
    rec.log(_path(prefix, "latent/pairs"), rr.Points3D(xyz, colors=colors, radii=-2.0), static=True)


def log_metrics(rec: rr.RecordingStream, run: RunInfo, episode_metrics: list[dict], prefix: str = "") -> None:
    """``metrics/<name>``: one scalar (or one row of scalars, for a vector metric) per episode,
    at the episode's end: sim_time (episode+1)*M decision seconds, step (episode+1)*M - 1."""
    rows = sorted((m for m in episode_metrics if "episode" in m), key=lambda m: int(m["episode"]))
    names = sorted({k for m in rows for k in m if k != "episode"})
    m = run.steps_per_episode
    for name in names:
        found = [(int(row["episode"]), _metric_value(row.get(name))) for row in rows]
        found = [(e, v) for e, v in found if v is not None]
        widths = {v.size for _, v in found}
        if not found or len(widths) != 1:
            continue  # not numeric, or a vector metric of changing length
        episode = np.array([e for e, _ in found], dtype=np.int64)
        values = np.stack([v for _, v in found])
        times = _time_columns((episode + 1) * m * run.decision_step_s, (episode + 1) * m - 1, episode)
        path = _path(prefix, f"metrics/{rr.escape_entity_path_part(name)}")
        label = f"{run.variant} seed {run.seed}: {name}"
        width = values.shape[1]
        rec.log(
            path, rr.SeriesLines(names=[label] if width == 1 else [f"{label}[{i}]" for i in range(width)]), static=True
        )
        rec.send_columns(
            path, indexes=times, columns=rr.Scalars.columns(scalars=values[:, 0] if width == 1 else values)
        )


# ----------------------------------------------------------------------------- blueprints


def run_blueprint(prefix: str = "") -> rrb.Blueprint:
    """A robot view with the trail, the latent space, and the time series of one run."""
    root = "/" + prefix.strip("/") if prefix.strip("/") else ""
    return rrb.Blueprint(
        rrb.Horizontal(
            _robot_view(prefix, name="robot & end-effector trail"),
            rrb.Vertical(
                rrb.Spatial3DView(name="latent pairs (colour: density)", origin=f"{root}/latent"),
                rrb.Tabs(
                    *[
                        rrb.TimeSeriesView(
                            name=f"joint {k} velocity",
                            origin=f"{root}/joints/j{k}",
                            contents=["$origin/commanded", "$origin/measured"],
                        )
                        for k in range(1, N_JOINTS + 1)
                    ],
                    rrb.TimeSeriesView(name="actions", origin=f"{root}/actions"),
                    rrb.TimeSeriesView(name="metrics", origin=f"{root}/metrics"),
                ),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=False,
    )


def experiment_blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    """One 3D robot view per run, side by side, and the runs' metrics below."""
    views = [_robot_view(p, name=p.replace("/", " ")) for p in prefixes]
    metrics = rrb.TimeSeriesView(name="metrics (all runs)", origin="/", contents=[f"/{p}/metrics/**" for p in prefixes])
    return rrb.Blueprint(rrb.Vertical(rrb.Grid(*views), metrics, row_shares=[3, 1]), rrb.TimePanel(timeline="sim_time"))


def _robot_view(prefix: str, name: str) -> rrb.Spatial3DView:
    root = "/" + prefix.strip("/") if prefix.strip("/") else ""
    trail = f"{root}/end_effector/trail"
    start, cursor = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    everything_so_far = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(t, start=start, end=cursor) for t in TIMELINES])
    return rrb.Spatial3DView(
        name=name,
        origin=root or "/",
        contents=["$origin/robot/**", "$origin/end_effector/**"],
        eye_controls=rrb.EyeControls3D(position=[1.9, -1.9, 1.5], look_target=[0.0, 0.0, 0.55], eye_up=[0, 0, 1]),
        overrides={
            trail: [everything_so_far],  # the trail up to the time cursor
            f"{root}/robot/lbr_iiwa/collision_geometries": [rrb.EntityBehavior(visible=False)],
        },
    )


# ----------------------------------------------------------------------------- live


class LiveRecording:
    """Watch a running run: a RecordingStream of the run, served over gRPC from this process.

    ``url`` (``rerun+http://127.0.0.1:PORT/proxy``) is what a viewer connects to: ``rerun URL``
    natively, or a web viewer with ``?url=URL``. The server keeps what was logged in memory (up
    to ``server_memory_limit``; static data such as the robot is never dropped), so a viewer
    that connects late still gets the robot and every episode so far, then follows live.

    Call ``log_episode(pairs, control_steps)`` with each episode's tables as it is stored,
    ``log_metrics`` / ``log_latent`` whenever those are known, and ``close()`` at the end.
    With ``keep_copy=True`` a copy of the stream is kept in memory and ``close()`` returns it
    as the bytes of one valid .rrd file (what a viewer connected from the start received).
    """

    def __init__(
        self,
        run: RunInfo,
        port: int = 9876,
        *,
        bind_ip: str = "127.0.0.1",
        server_memory_limit: str = "1GiB",
        keep_copy: bool = False,
        control_stride: int = 1,
    ) -> None:
        if not 0 < port < 65536:
            raise ValueError(f"port must be in 1..65535 (rerun 0.41 does not report a port 0 picks), got {port}")
        self.run = run
        self.control_stride = control_stride
        self.episodes_logged: list[int] = []
        self.rec = _new_stream(APP_RUN, run.run_id)
        # The binary stream first takes what the stream has buffered so far (its properties);
        # set_sinks then tees it with the gRPC server.
        self._copy = rr.binary_stream(recording=self.rec) if keep_copy else None
        server = rr.GrpcServerSink(bind_ip=bind_ip, port=port, server_memory_limit=server_memory_limit)
        sinks = [server] if self._copy is None else [server, self._copy]
        self.rec.set_sinks(*sinks, default_blueprint=run_blueprint(""))
        host = "127.0.0.1" if bind_ip in ("0.0.0.0", "::", "") else bind_ip
        self.url = f"rerun+http://{host}:{port}/proxy"
        self._closed = False
        try:
            self.rec.send_recording_name(f"{run.variant} seed {run.seed} ({run.run_id}, live)")
            log_robot_model(self.rec, "")
            self.rec.flush()  # a server that could not bind fails here
        except RuntimeError as exc:
            self._closed = True
            self.rec.disconnect()
            raise OSError(f"no gRPC server on {bind_ip}:{port} (port in use?): {exc}") from exc

    def log_episode(self, pairs: pa.Table, control_steps: pa.Table) -> None:
        """Append one stored episode (or several) and push it to connected viewers."""
        append_episodes(self.rec, self.run, pairs, control_steps, "", control_stride=self.control_stride)
        self.rec.flush()
        self.episodes_logged.extend(sorted(set(_ints(pairs, "episode").tolist())))

    def log_metrics(self, episode_metrics: list[dict]) -> None:
        """Per-episode metrics, e.g. one episode's dict as soon as it is computed."""
        log_metrics(self.rec, self.run, episode_metrics, "")
        self.rec.flush()

    def log_latent(self, latent: np.ndarray, latent_density: np.ndarray | None = None) -> None:
        """The latent space (static: a newer call replaces the points shown)."""
        log_latent(self.rec, latent, latent_density, "")
        self.rec.flush()

    def close(self) -> bytes | None:
        """Stop logging; return the kept copy as .rrd bytes if ``keep_copy`` was set.

        rerun 0.41: the server shuts down (frees the port) at once if no viewer is connected;
        otherwise it goes on serving the connected viewers, without telling them the stream
        ended, and shuts down when the last one leaves."""
        if self._closed:
            return None
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()  # drops the sinks: the server shuts down, the copy gets its footer
        return self._copy.read() if self._copy is not None else None

    def __enter__(self) -> LiveRecording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- web viewer

# rerun's web viewer: its script and its Wasm module, named as rerun's own page loads them.
WEB_VIEWER_VERSION = rr.__version__
WEB_VIEWER_ASSETS = {"re_viewer.js": "text/javascript", "re_viewer_bg.wasm": "application/wasm"}
_WEB_VIEWER_HOST = """
import sys, threading
import rerun
rerun.serve_web_viewer(web_port=int(sys.argv[1]), open_browser=False)
threading.Event().wait()
"""


def copy_web_viewer(destination: Path, port: int, timeout: float = 60.0) -> None:
    """Write the web viewer that ships inside rerun-sdk (``WEB_VIEWER_ASSETS``) into ``destination``.

    rerun hosts it only from its own HTTP server, which listens on every interface and cannot
    be stopped once started; a child process hosts it on ``port`` for the copy and is ended
    after it, so the service itself never opens that port. Each file is written under a
    temporary name and renamed, so a reader never sees half a file."""
    import httpx

    destination.mkdir(parents=True, exist_ok=True)
    host = subprocess.Popen(
        [sys.executable, "-c", _WEB_VIEWER_HOST, str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + timeout
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=timeout) as client:
            for name in WEB_VIEWER_ASSETS:
                while True:
                    try:
                        with client.stream("GET", f"/{name}") as response:
                            response.raise_for_status()
                            partial = destination / f".{name}.part"
                            with partial.open("wb") as out:
                                for chunk in response.iter_bytes():
                                    out.write(chunk)
                            partial.replace(destination / name)
                        break
                    except httpx.TransportError:
                        if host.poll() is not None or time.monotonic() > deadline:
                            raise
                        time.sleep(0.1)  # not listening yet
    finally:
        host.kill()
        host.wait()


# ----------------------------------------------------------------------------- colours


_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


def colormap(values01: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1] -> (n, 4) uint8 RGBA along a 5-stop viridis."""
    x = np.clip(np.nan_to_num(np.asarray(values01, dtype=np.float64), nan=0.0), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.minimum(np.floor(x).astype(int), len(_VIRIDIS) - 2)
    frac = (x - lo)[:, None]
    rgb = _VIRIDIS[lo] * (1 - frac) + _VIRIDIS[lo + 1] * frac
    return np.column_stack([np.round(rgb).astype(np.uint8), np.full(len(x), 255, np.uint8)])


_CYCLE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def episode_colors(episode: np.ndarray, episodes: int | None = None) -> np.ndarray:
    """A colour per row by episode index, the same whichever batch the row comes in: along
    viridis from episode 0 (dark blue) to episode ``episodes``-1 (yellow) when the number of
    episodes is known, else a 10-colour cycle."""
    episode = np.asarray(episode, dtype=np.int64)
    if episodes is None:
        rgb = _CYCLE[episode % len(_CYCLE)]
        return np.column_stack([rgb, np.full(len(episode), 255, np.uint8)])
    return colormap(episode / max(episodes - 1, 1))


def density_colors(density: np.ndarray) -> np.ndarray:
    """Low density (novel) dark, high density yellow; log scale when every density is > 0."""
    values = np.log(density) if np.all(density > 0) else density
    finite = np.isfinite(values)
    if not finite.any():
        return colormap(np.zeros(len(values)))
    lo, hi = values[finite].min(), values[finite].max()
    return colormap((values - lo) / (hi - lo) if hi > lo else np.zeros(len(values)))


# ----------------------------------------------------------------------------- helpers


def _new_stream(app_id: str, recording_id: str) -> rr.RecordingStream:
    # One explicit stream per job; nothing global, so concurrent recordings don't mix.
    return rr.RecordingStream(app_id, recording_id=recording_id)


def _streamed(app_id: str, recording_id: str, log: Callable[[rr.RecordingStream], Iterator[None]]) -> Iterator[bytes]:
    """The .rrd that ``log`` writes into a new RecordingStream, yielded piece by piece as the
    SDK encodes it, never whole in memory.

    ``log`` runs in a thread of its own into a stream whose file sink is a named pipe that this
    generator reads (one file, one footer: what ``rec.save`` writes). After each block ``log``
    yields, the stream is flushed, which waits until the reader has taken what did not fit in
    the pipe: a slow reader holds up the logging, so no more than a block waits in memory.
    Closing the generator early (a client that went away) stops ``log`` after its current
    block; an error in ``log`` is raised here once the bytes written before it are read."""
    with tempfile.TemporaryDirectory(prefix="sanex-rrd-") as directory:
        pipe = os.path.join(directory, "recording.rrd")
        os.mkfifo(pipe, 0o600)
        fd = os.open(pipe, os.O_RDONLY | os.O_NONBLOCK)  # a reader first, so the sink's open does not block
        opened, stop, failures = threading.Event(), threading.Event(), []

        def build() -> None:
            rec = _new_stream(app_id, recording_id)
            try:
                rec.save(pipe)
                opened.set()
                for _ in log(rec):
                    rec.flush()
                    if stop.is_set():
                        break
            except Exception as exc:  # raised to the reader
                failures.append(exc)
            finally:
                opened.set()
                rec.disconnect()  # writes the footer and closes the pipe: the reader's end of file

        builder = threading.Thread(target=build, name=f"rrd-{recording_id}", daemon=True)
        builder.start()
        try:
            opened.wait()
            os.set_blocking(fd, True)
            while piece := os.read(fd, READ_BYTES):
                yield piece
        finally:
            stop.set()
            while os.read(fd, READ_BYTES):  # the builder's last block and footer, so that it can end
                pass
            os.close(fd)
            builder.join()
    if failures:
        raise failures[0]


def _path(prefix: str, path: str) -> str:
    """``/{prefix}/{path}`` without doubled or trailing slashes ("" for the root)."""
    parts = [p for p in (prefix.strip("/"), path.strip("/")) if p]
    return "/" + "/".join(parts) if parts else ""


def _frame_prefix(prefix: str) -> str | None:
    return f"{prefix.strip('/')}/" if prefix.strip("/") else None


@lru_cache(maxsize=64)
def _urdf_tree(prefix: str) -> rru.UrdfTree:
    """The URDF, its frames named ``{prefix}/lbr_iiwa_link_i`` and its static joint origins at
    ``{prefix}/robot/tf_static`` (parsed once per prefix)."""
    return rru.UrdfTree.from_file_path(
        urdf_file(), frame_prefix=_frame_prefix(prefix), static_transform_entity_path=_path(prefix, "robot/tf_static")
    )


def _revolute_joints(tree: rru.UrdfTree) -> list:
    joints = [j for j in tree.joints() if j.joint_type in ("revolute", "continuous", "prismatic")]
    if len(joints) != N_JOINTS:
        raise ValueError(f"the URDF has {len(joints)} movable joints, the tables {N_JOINTS}")
    return joints


def _thin(control_steps: pa.Table, per_decision: int, stride: int) -> pa.Table:
    if stride == 1 or not control_steps.num_rows:
        return control_steps
    k = _ints(control_steps, "control_step")
    return control_steps.filter(pa.array(((k + 1) % stride == 0) | (k == per_decision - 1)))


def _time_columns(sim_time_s: np.ndarray, step: np.ndarray, episode: np.ndarray) -> list[rr.TimeColumn]:
    return [
        rr.TimeColumn("sim_time", duration=np.asarray(sim_time_s, dtype=np.float64)),
        rr.TimeColumn("step", sequence=np.asarray(step, dtype=np.int64)),
        rr.TimeColumn("episode", sequence=np.asarray(episode, dtype=np.int64)),
    ]


def _ints(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy().astype(np.int64)


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)


def _metric_value(value) -> np.ndarray | None:
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float, np.integer, np.floating)):
        return np.array([float(value)])
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            array = np.asarray(value, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            return None
        return array if array.size else None
    return None
