"""Rerun recordings (service/artifacts/recording.py), built from real engine runs and read back with the
rerun SDK's own reader, the ``rerun rrd verify`` CLI and, for a live run, a second process
that follows the gRPC stream the way a viewer does (``rerun download URL``).

The test with a real (headless) viewer (marked `viewer`) needs a Vulkan adapter (a GPU or
Mesa's lavapipe) and runs only with SANEX_VIEWER_TESTS=1.
"""

from __future__ import annotations

import socket
import subprocess
import threading
import time

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from rerun.chunk import RrdReader

from engine.config import ExperimentConfig
from engine.density import gaussian_kde_log_density
from engine.encoders import PCAEncoder
from engine.records import pairs_from_table
from engine.runner import JobSpec, run_job
from service.artifacts.recording import LiveRecording, RunInfo, append_episodes, experiment_recording, run_recording
from tests.helpers import rrd
from tests.helpers.server import free_port

TIMELINES = {"sim_time", "step", "episode"}
JOINTS = [f"lbr_iiwa_joint_{k}" for k in range(1, 8)]


# ----------------------------------------------------------------------------- data


def _engine_run(run_id: str, variant: str, seed: int) -> dict:
    config = ExperimentConfig(episodes=2, steps_per_episode=5, seed=seed)
    results = list(run_job(JobSpec(run_id, variant, config)))
    pairs = pa.concat_tables([r.pairs for r in results])
    control = pa.concat_tables([r.control_steps for r in results])
    encoder = PCAEncoder(config)
    encoder.fit(pairs_from_table(pairs))
    latent = encoder.encode(pairs_from_table(pairs))
    density = np.exp(gaussian_kde_log_density(latent, latent, config.kde_bandwidth))
    metrics = []
    for r in results:
        xyz = np.column_stack([r.pairs.column(c).to_numpy() for c in ("ee_x", "ee_y", "ee_z")])
        path_m = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
        metrics.append(
            {
                "episode": r.episode,
                "ee_path_m": path_m,
                "ee_mean_xyz": xyz.mean(axis=0).tolist(),
                "stop_reason": "not a number",
            }
        )
    return {
        "run": RunInfo.from_config(run_id, variant, config, experiment_id="exp1"),
        "results": results,
        "pairs": pairs,
        "control": control,
        "latent": latent,
        "density": density,
        "metrics": metrics,
    }


@pytest.fixture(scope="module")
def baseline():
    return _engine_run("r1", "baseline", 0)


@pytest.fixture(scope="module")
def pca():
    return _engine_run("r2", "pca", 1)


def _args(d: dict) -> tuple:
    return d["run"], d["pairs"], d["control"], d["latent"], d["density"], d["metrics"]


# ----------------------------------------------------------------------------- reading back


def _check_run(grouped, prefix: str, d: dict) -> None:
    """The entities, counts and timelines of one run under ``prefix`` ("" or "/variant/seed_s")."""
    pairs, control, m = d["pairs"], d["control"], d["run"].steps_per_episode
    n_pairs, n_control = pairs.num_rows, control.num_rows
    assert n_pairs == 10 and n_control == 10 * d["run"].control_steps_per_decision
    p = prefix

    # the robot: static meshes of all 8 links, static joint origins, the mount edge
    visuals = [e for e in grouped if e.startswith(f"{p}/robot/lbr_iiwa/visual_geometries/")]
    assert len({v.split("/visual_geometries/")[1].split("/")[0] for v in visuals}) == 8
    assert all(c.is_static for v in visuals for c in grouped[v])
    assert rrd.rows(grouped, f"{p}/robot/tf_static", static=True) == 7
    assert all(c.is_static for c in grouped[f"{p}/robot/mount"])
    # ... animated: one transform per control step and joint
    for joint in JOINTS:
        assert rrd.rows(grouped, f"{p}/robot/joints/{joint}") == n_control, joint

    # the trail: one point per decision step (pairs row), one per row
    trail = f"{p}/end_effector/trail"
    assert rrd.rows(grouped, trail) == n_pairs
    positions = rrd.column(grouped, trail, "Points3D:positions")
    assert all(len(row) == 1 for row in positions)
    expected = np.column_stack([pairs.column(c).to_numpy() for c in ("ee_x", "ee_y", "ee_z")])
    np.testing.assert_allclose(np.array([row[0] for row in positions]), expected, atol=1e-6)
    colors = [row[0] for row in rrd.column(grouped, trail, "Points3D:colors")]
    assert len(set(colors)) == 2  # coloured by episode: two episodes, two colours

    for k in range(1, 8):
        assert rrd.rows(grouped, f"{p}/actions/a{k}") == n_pairs
        for series, column in (("commanded", f"v{k}"), ("measured", f"dq{k}")):
            path = f"{p}/joints/j{k}/{series}"
            assert rrd.rows(grouped, path) == n_control
            values = np.array([row[0] for row in rrd.column(grouped, path, "Scalars:scalars")])
            np.testing.assert_allclose(values, control.column(column).to_numpy())

    # latent: one static batch of one point per pair
    latent = grouped[f"{p}/latent/pairs"]
    assert all(c.is_static for c in latent)
    assert len(rrd.column(grouped, f"{p}/latent/pairs", "Points3D:positions")[0]) == n_pairs

    # metrics: one row per episode; the non-numeric "stop_reason" is left out
    assert rrd.rows(grouped, f"{p}/metrics/ee_path_m") == 2
    assert [len(row) for row in rrd.column(grouped, f"{p}/metrics/ee_mean_xyz", "Scalars:scalars")] == [3, 3]
    assert f"{p}/metrics/stop_reason" not in grouped

    # timelines: all three on every temporal entity, monotonic, with the documented values
    temporal = [e for e, cs in grouped.items() if e.startswith(f"{p}/") and not all(c.is_static for c in cs)]
    assert temporal
    for entity in temporal:
        for chunk in grouped[entity]:
            assert chunk.is_static or set(chunk.timeline_names) == TIMELINES, entity
    # (in sim_time order: distinct simulated times, step and episode never going back)
    decision = d["run"].decision_step_s
    global_step = pairs.column("episode").to_numpy() * m + pairs.column("step").to_numpy()
    for entity, t_expected, step_expected, episode_expected in (
        (trail, global_step * decision, global_step, pairs.column("episode").to_numpy()),
        (
            f"{p}/robot/joints/{JOINTS[0]}",
            control.column("t").to_numpy(),
            control.column("episode").to_numpy() * m + control.column("step").to_numpy(),
            control.column("episode").to_numpy(),
        ),
        (f"{p}/metrics/ee_path_m", np.array([m, 2 * m]) * decision, np.array([m - 1, 2 * m - 1]), np.array([0, 1])),
    ):
        sim, step, episode = (rrd.timeline(grouped, entity, t) for t in ("sim_time", "step", "episode"))
        assert np.all(np.diff(sim) > 0) and np.all(np.diff(step) >= 0) and np.all(np.diff(episode) >= 0), entity
        np.testing.assert_allclose(sim / 1e9, t_expected, atol=1e-9)
        assert list(step) == list(step_expected) and list(episode) == list(episode_expected), entity


# ----------------------------------------------------------------------------- tests


def test_run_recording_holds_the_run(baseline, tmp_path, rerun_env):
    path = tmp_path / "run.rrd"
    path.write_bytes(b"".join(run_recording(*_args(baseline))))
    reader = RrdReader(path)
    [recording] = reader.recordings()
    assert (recording.application_id, recording.recording_id) == ("sanex-run", "r1")
    assert len(reader.blueprints()) == 1
    _check_run(rrd.by_entity(rrd.chunks(path)), "", baseline)
    rrd.verify(path, rerun_env)


def test_robot_in_the_recording_is_where_the_simulation_put_it(baseline, tmp_path):
    """Composing the recorded joint transforms (forward kinematics in the viewer's terms) at
    the end of a decision step gives the end-effector position PyBullet reports for the next
    decision step's state."""
    path = tmp_path / "run.rrd"
    path.write_bytes(b"".join(run_recording(*_args(baseline))))
    grouped = rrd.by_entity(rrd.chunks(path))
    translations = {j: rrd.column(grouped, f"/robot/joints/{j}", "Transform3D:translation") for j in JOINTS}
    quaternions = {j: rrd.column(grouped, f"/robot/joints/{j}", "Transform3D:quaternion") for j in JOINTS}
    control, pairs = baseline["control"], baseline["pairs"]
    per = baseline["run"].control_steps_per_decision
    columns = ("episode", "step", "ee_x", "ee_y", "ee_z")
    ee = {(e, s): xyz for e, s, *xyz in zip(*(pairs.column(c).to_pylist() for c in columns), strict=False)}
    checked = 0
    control_index = zip(*(control.column(c).to_pylist() for c in ("episode", "step", "control_step")), strict=False)
    for row, (e, s, k) in enumerate(control_index):
        if k != per - 1 or (e, s + 1) not in ee:
            continue
        pose = np.eye(4)
        for j in JOINTS:
            pose = pose @ _matrix(translations[j][row][0], quaternions[j][row][0])
        np.testing.assert_allclose(pose[:3, 3], ee[(e, s + 1)], atol=1e-4)
        checked += 1
    assert checked == 8  # 2 episodes x 4 steps that have a next step


def _matrix(translation, xyzw) -> np.ndarray:
    x, y, z, w = xyzw
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = translation
    return m


def test_experiment_recording_lays_runs_side_by_side(baseline, pca, tmp_path, rerun_env):
    path = tmp_path / "experiment.rrd"
    path.write_bytes(b"".join(experiment_recording([_args(baseline), _args(pca)])))
    reader = RrdReader(path)
    [recording] = reader.recordings()
    assert (recording.application_id, recording.recording_id) == ("sanex-experiment", "exp1")
    grouped = rrd.by_entity(rrd.chunks(path))
    runs = {"/".join(e.split("/")[1:3]) for e in grouped if e.count("/") >= 2 and not e.startswith("/__")}
    assert runs == {"baseline/seed_0", "pca/seed_1"}
    for prefix, d in (("/baseline/seed_0", baseline), ("/pca/seed_1", pca)):
        _check_run(grouped, prefix, d)
        # each robot has its own named frames, hung below its own entity path
        child = rrd.column(grouped, f"{prefix}/robot/joints/{JOINTS[0]}", "Transform3D:child_frame")
        assert child[0] == [f"{prefix[1:]}/lbr_iiwa_link_1"]
        mount = grouped[f"{prefix}/robot/mount"][0].to_record_batch()
        assert mount.column("Transform3D:parent_frame").to_pylist() == [[f"tf#{prefix}/robot"]]
        assert mount.column("Transform3D:child_frame").to_pylist() == [[f"{prefix[1:]}/lbr_iiwa_link_0"]]

    # the blueprint: one 3D view per run, in a Grid
    [blueprint] = reader.blueprints()
    views, grids = {}, []
    for chunk in rrd.chunks(path, store=blueprint):
        batch = chunk.to_record_batch()
        names = batch.schema.names

        def value(name, batch=batch, names=names):
            return batch.column(name).to_pylist()[0] if name in names else None

        if value("ViewBlueprint:class_identifier") == ["3D"]:
            views[chunk.entity_path.strip("/")] = value("ViewBlueprint:space_origin")[0]
        if value("ContainerBlueprint:container_kind") == [4]:  # ContainerKind.Grid
            grids.append(value("ContainerBlueprint:contents"))
    assert sorted(views.values()) == ["/baseline/seed_0", "/pca/seed_1"]
    assert len(grids) == 1 and sorted(grids[0]) == sorted(views)
    rrd.verify(path, rerun_env)


def test_control_stride_thins_only_the_control_steps(baseline, tmp_path):
    per = baseline["run"].control_steps_per_decision
    path = tmp_path / "thin.rrd"
    path.write_bytes(b"".join(run_recording(*_args(baseline), control_stride=per)))
    grouped = rrd.by_entity(rrd.chunks(path))
    assert rrd.rows(grouped, "/end_effector/trail") == baseline["pairs"].num_rows
    # one control step (the last) per decision step
    assert rrd.rows(grouped, f"/robot/joints/{JOINTS[0]}") == baseline["pairs"].num_rows
    assert rrd.rows(grouped, "/joints/j1/measured") == baseline["pairs"].num_rows


def _long_control(d: dict, copies: int) -> list[pa.Table]:
    """The run's control steps repeated as ``copies`` later episodes each: one block a copy."""
    control = d["control"]
    episodes = pc.max(control["episode"]).as_py() + 1
    return [
        control.set_column(1, "episode", pc.add(control["episode"], pa.scalar(k * episodes, pa.int32())))
        for k in range(copies)
    ]


def _counted(blocks):
    """The control steps of ``blocks`` batch by batch, and the list of the blocks' rows taken so far."""
    taken = []

    def control():
        for block in blocks:
            taken.append(block.num_rows)
            yield from block.to_batches()

    return control(), taken


def test_a_recording_is_streamed_as_it_is_built(baseline, tmp_path, rerun_env):
    """The first bytes arrive while most blocks of control steps are still to be read: the
    builder waits on its reader (one file sink into a pipe), so the recording is never whole
    in memory; the pieces still make one valid .rrd holding every row."""
    blocks = _long_control(baseline, 12)
    control, taken = _counted(blocks)
    run, pairs, _, latent, density, metrics = _args(baseline)
    pieces = run_recording(run, pairs, control, latent, density, metrics)
    first = next(pieces)
    assert first and len(taken) < len(blocks)
    rest = list(pieces)
    assert len(rest) > 1 and len(taken) == len(blocks)
    path = tmp_path / "streamed.rrd"
    path.write_bytes(first + b"".join(rest))
    rrd.verify(path, rerun_env)
    grouped = rrd.by_entity(rrd.chunks(path))
    assert rrd.rows(grouped, f"/robot/joints/{JOINTS[0]}") == sum(b.num_rows for b in blocks)
    assert rrd.rows(grouped, "/end_effector/trail") == pairs.num_rows


def test_a_recording_closed_early_stops_its_builder(baseline):
    blocks = _long_control(baseline, 12)
    control, taken = _counted(blocks)
    run, pairs, _, latent, density, metrics = _args(baseline)
    pieces = run_recording(run, pairs, control, latent, density, metrics)
    next(pieces)
    pieces.close()  # a client that went away
    assert len(taken) < len(blocks)
    assert not [t for t in threading.enumerate() if t.name.startswith("rrd-")]


def test_an_error_while_building_is_raised_to_the_reader():
    with pytest.raises(ValueError, match="at least one run"):
        b"".join(experiment_recording([], experiment_id="exp1"))


def test_live_recording_is_followed_episode_by_episode(baseline, tmp_path, rerun_env):
    """A second process connects to the live URL like a viewer (``rerun download`` is a gRPC
    client of the same proxy) and sees each episode once it is logged; the kept copy is one
    valid .rrd holding the whole run."""
    live = LiveRecording(baseline["run"], port=free_port(), keep_copy=True)
    assert live.url.startswith("rerun+http://127.0.0.1:") and live.url.endswith("/proxy")
    out = tmp_path / "follower"
    out.mkdir()
    follower = subprocess.Popen(
        [rrd.rerun_binary(), "download", live.url, "-o", str(out)],
        env=rerun_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        expected = 0
        for result in baseline["results"]:
            live.log_episode(result.pairs, result.control_steps)
            expected += result.pairs.num_rows
            deadline = time.monotonic() + 15
            seen = None
            while time.monotonic() < deadline:
                files = list(out.glob("*.rrd"))
                seen = rrd.trail_points(files[0]) if files else None
                if seen == expected:
                    break
                time.sleep(0.1)
            assert seen == expected, f"after episode {result.episode} the follower saw {seen} of {expected} points"
        live.log_metrics(baseline["metrics"])
        live.log_latent(baseline["latent"], baseline["density"])
        assert live.episodes_logged == [0, 1]
        copy = live.close()
    finally:
        live.close()
        # rerun 0.41 keeps serving a client still connected at close() and never tells it the
        # stream ended: the follower has to be stopped; the server then shuts down.
        follower.terminate()
        follower.wait(timeout=10)
    port = int(live.url.rsplit(":", 1)[1].split("/")[0])
    deadline = time.monotonic() + 10
    while _listening(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _listening(port), "the gRPC server still listens after close() with no client left"
    path = tmp_path / "live_copy.rrd"
    path.write_bytes(copy)
    _check_run(rrd.by_entity(rrd.chunks(path)), "", baseline)
    assert len(RrdReader(path).blueprints()) == 1  # the default blueprint went to the copy too
    rrd.verify(path, rerun_env)


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


def test_live_recording_on_a_taken_port_fails_loudly(baseline):
    with LiveRecording(baseline["run"], port=free_port()) as first:
        port = int(first.url.rsplit(":", 1)[1].split("/")[0])
        with pytest.raises(OSError, match="port in use"):
            LiveRecording(baseline["run"], port=port)


def test_episode_append_is_the_same_as_one_batch(baseline, tmp_path):
    """Logging episode by episode (the live path) gives the rows of logging all at once."""
    import rerun as rr

    rec = rr.RecordingStream("sanex-run", recording_id="append")
    memory = rec.memory_recording()
    for result in baseline["results"]:
        append_episodes(rec, baseline["run"], result.pairs, result.control_steps)
    rec.flush()
    path = tmp_path / "appended.rrd"
    path.write_bytes(memory.drain_as_bytes())
    grouped = rrd.by_entity(rrd.chunks(path))
    assert rrd.rows(grouped, "/end_effector/trail") == baseline["pairs"].num_rows
    for joint in JOINTS:
        assert rrd.rows(grouped, f"/robot/joints/{joint}") == baseline["control"].num_rows


@pytest.mark.viewer
def test_live_recording_in_a_headless_viewer(baseline, rerun_env, monkeypatch):
    from rerun.experimental import ViewerClient

    for key in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(key, rerun_env[key])
    m = baseline["run"].steps_per_episode
    with LiveRecording(baseline["run"], port=free_port()) as live:
        viewer = ViewerClient.spawn(
            headless=True, port=free_port(), executable_path=rrd.RERUN, hide_welcome_screen=True
        )
        try:
            viewer.open(live.url)
            for result in baseline["results"]:
                live.log_episode(result.pairs, result.control_steps)
                last = (result.episode + 1) * m - 1
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline:
                    state = viewer.get_state()
                    [rec] = [r for r in state.recordings if r.store_id == state.active_recording] or [None]
                    step = {t.name: t for t in rec.timelines}.get("step") if rec else None
                    if step is not None and step.end == last:
                        break
                    time.sleep(0.2)
                assert step is not None and step.end == last
            graph = viewer.get_transform_graph()
            edges = {(e["parent"], e["child"]) for e in graph["edges"]}
            assert ("tf#/robot", "lbr_iiwa_link_0") in edges  # the robot hangs below the scene root
            assert {(f"lbr_iiwa_link_{k - 1}", f"lbr_iiwa_link_{k}") for k in range(1, 8)} <= edges
            assert all(not view.reports for view in viewer.get_state().views)
            assert viewer.take_screenshot(max_size=640)[:8] == b"\x89PNG\r\n\x1a\n"
        finally:
            viewer.quit()
