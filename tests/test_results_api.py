"""Evaluation and recordings through a real `sanex serve`: metrics equal the pure functions,
reports aggregate them as by hand, the HTML report renders in Chromium, recordings read back
with the rerun SDK and hold what DuckDB holds, and a live run is followed episode by episode."""

from __future__ import annotations

import io
import json
import re
import subprocess
import time

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from evaluation.data import run_data_from_tables
from evaluation.report import run_metrics
from service.artifacts.plots import FIGURE_NAMES
from storage.catalog import Catalog
from tests.helpers import rrd
from tests.helpers.browser import CHROMIUM, CHROMIUM_FLAGS
from tests.helpers.server import SANEX, wait_experiment, wait_for, wait_report

CONFIG = {"episodes": 4, "steps_per_episode": 10}
VARIANTS = ["baseline", "pca", "autoencoder", "uniform", "max_speed", "pink", "ou"]

pytestmark = pytest.mark.slow  # nearly every test reads the one experiment of fourteen runs below


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


@pytest.fixture(scope="module")
def experiment(server):
    with server.client() as c:
        exp = c.post(
            "/experiments", json={"name": "results", "variants": VARIANTS, "seeds": [0, 1], "config": CONFIG}
        ).json()
        exp = wait_experiment(c, exp["id"], timeout=300)
        assert wait_report(c, exp["id"]).status_code == 200  # the report and its figures, stored by its jobs
    assert exp["status"] == "succeeded"
    return exp


def run_of(experiment, variant, seed=0):
    return next(r for r in experiment["runs"] if r["variant"] == variant and r["seed"] == seed)


def stored(client, run):
    table = pq.read_table(io.BytesIO(client.get(f"/runs/{run['id']}/pairs").content))
    return run_data_from_tables(run["id"], run["variant"], ExperimentConfig(**run["config"]), table)


def assert_close(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_close(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=False):
            assert_close(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12)
    else:
        assert a == b


@pytest.mark.parametrize(
    "variant, encoder", [("pca", "own"), ("pca", "pca"), ("baseline", "pca"), ("uniform", "autoencoder")]
)
def test_metrics_through_the_api_equal_the_pure_functions(client, experiment, variant, encoder):
    run = run_of(experiment, variant)
    body = client.get(f"/runs/{run['id']}/metrics", params={"checkpoints": "2,4", "encoder": encoder}).json()
    assert body["partial"] is False and body["episodes_available"] == 4
    expected = [m.model_dump() for m in run_metrics(stored(client, run), [2, 4], encoder)]
    assert_close(body["checkpoints"][0]["entropy"], expected[0]["entropy"])
    for got, want in zip(body["checkpoints"], expected, strict=False):
        for key in (
            "entropy",
            "mean_density",
            "reconstruction_mse",
            "joint_grid_cells",
            "ee_voxels",
            "knn_entropy",
            "mean_abs_action_deg_s",
        ):
            assert_close(got[key], want[key])
    again = client.get(f"/runs/{run['id']}/metrics", params={"checkpoints": "2,4", "encoder": encoder}).json()
    assert again == body  # served from the stored values the second time


def test_default_checkpoints_are_quarters_of_the_stored_episodes(client, experiment):
    body = client.get(f"/runs/{run_of(experiment, 'autoencoder')['id']}/metrics").json()
    assert [c["checkpoint"] for c in body["checkpoints"]] == [1, 2, 3, 4]
    assert all(c["encoder_kind"] == "autoencoder" for c in body["checkpoints"])


@pytest.mark.parametrize(
    "params, field",
    [
        ({"checkpoints": "2,9"}, "checkpoints"),
        ({"checkpoints": "0"}, "checkpoints"),
        ({"checkpoints": "a,b"}, "checkpoints"),
        ({"encoder": "tsne"}, "encoder"),
    ],
)
def test_bad_metric_queries_are_422_naming_the_field(client, experiment, params, field):
    response = client.get(f"/runs/{run_of(experiment, 'pca')['id']}/metrics", params=params)
    assert response.status_code == 422 and response.json()["detail"][0]["loc"][-1] == field


def test_a_baseline_run_has_no_own_encoder(client, experiment):
    response = client.get(f"/runs/{run_of(experiment, 'baseline')['id']}/metrics", params={"encoder": "own"})
    assert response.status_code == 422 and "no encoder of its own" in response.text


def test_the_report_aggregates_the_per_run_metrics_over_seeds_as_by_hand(client, experiment):
    report = wait_report(client, experiment["id"], {"checkpoints": "2,4"}).json()
    for variant in ("autoencoder", "pca"):
        per_seed = [
            client.get(
                f"/runs/{run_of(experiment, variant, s)['id']}/metrics", params={"checkpoints": "4", "encoder": "own"}
            ).json()["checkpoints"][0]
            for s in (0, 1)
        ]
        row = next(r for r in report["table_5_2"]["rows"] if r["checkpoint"] == 4)["cells"][variant]
        entropy = np.array([m["entropy"] for m in per_seed])
        np.testing.assert_allclose(row["mean"], entropy.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(row["variance"], entropy.var(axis=0, ddof=1), rtol=1e-9, atol=1e-15)
        mse = next(r for r in report["table_5_6"]["rows"] if r["checkpoint"] == 4)["cells"][variant]
        values = [m["reconstruction_mse"] for m in per_seed]
        assert mse["mean"] == pytest.approx(np.mean(values)) and mse["variance"] == pytest.approx(
            np.var(values, ddof=1)
        )
    # Table 5.3's cross-matrix: one cell per (data variant, encoder) pair.
    table = report["table_5_3"]
    for row in table["rows"]:
        pairs = [(cell["data"], cell["encoder"]) for cell in row["cells"]]
        assert sorted(pairs) == sorted((d, e) for d in table["data_variants"] for e in table["encoder_kinds"])
    assert set(table["data_variants"]) == set(VARIANTS) and report["partial"] is False


def test_a_one_seed_report_has_no_variance(client):
    exp = client.post(
        "/experiments",
        json={
            "name": "one seed",
            "variants": ["baseline", "pca"],
            "seeds": [3],
            "config": {"episodes": 2, "steps_per_episode": 8},
        },
    ).json()
    wait_experiment(client, exp["id"])
    report = wait_report(client, exp["id"]).json()
    cells = [c for row in report["table_5_2"]["rows"] for c in row["cells"].values()]
    assert cells and all(c["variance"] is None and c["sd"] is None for c in cells)
    md = client.get(f"/experiments/{exp['id']}/report", params={"format": "markdown"}).text
    assert md.count("n = 1") == 1 and "± n/a" not in md  # said once, not in every cell


def test_sanex_report_waits_for_its_evaluation_with_a_progress_bar_and_prints_the_tables(server, experiment):
    """Each of these checkpoint lists is a report no one asked for yet: its evaluation job is
    queued by the first ask, so ``--no-wait`` finds it not stored, and a plain ``sanex report``
    waits for it."""

    def report(*args):
        command = [SANEX, "report", experiment["id"], "--url", server.url, *args]
        return subprocess.run(command, capture_output=True, text=True, timeout=300)

    asked = report("--checkpoints", "3", "--no-wait")
    assert asked.returncode == 0, asked.stderr
    (line,) = asked.stdout.splitlines()
    assert re.fullmatch(rf"{experiment['id']}: the report is not stored yet: its evaluation is \w+, .*", line)
    proc = report("--checkpoints", "4")
    assert proc.returncode == 0, proc.stderr
    assert f"evaluating {experiment['id']}" in proc.stderr and "stored" in proc.stderr  # the progress bar
    assert "Table 5.2" in proc.stdout and "Table 5.3" in proc.stdout and "Table 5.6" in proc.stdout
    assert "| 4 |" in proc.stdout


def test_every_figure_is_a_png_and_unknown_figures_are_404(client, experiment):
    for name in FIGURE_NAMES:
        response = client.get(f"/experiments/{experiment['id']}/figures/{name}.png")
        assert response.status_code == 200 and response.headers["content-type"] == "image/png"
        assert response.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get(f"/experiments/{experiment['id']}/figures/nope.png").status_code == 404


@pytest.mark.browser
def test_the_html_report_renders_in_headless_chromium_with_every_figure_loaded(client, experiment, tmp_path):
    html = client.get(f"/experiments/{experiment['id']}/report", params={"format": "html"}).text
    assert html.count("<img") == len(FIGURE_NAMES)
    probe = (
        "<script>window.addEventListener('load', () => { const s = [...document.images].map(i => "
        "i.complete && i.naturalWidth > 0); document.body.setAttribute('data-images', JSON.stringify(s)); });</script>"
    )
    page = tmp_path / "report.html"
    page.write_text(html.replace("</body>", probe + "</body>"))
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / 'profile'}",
            "--virtual-time-budget=5000",
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    match = re.search(r'data-images="([^"]*)"', proc.stdout)
    assert match, proc.stderr[-2000:]
    loaded = json.loads(match.group(1).replace("&quot;", '"'))
    assert loaded == [True] * len(FIGURE_NAMES)


def test_the_control_steps_download_in_three_formats_as_duckdb_stores_and_the_engine_produced_them(serve, tmp_path):
    server = serve(tmp_path / "data", workers=1)
    config = {"episodes": 3, "steps_per_episode": 4}
    with server.client() as c:
        exp = c.post("/experiments", json={"variants": ["uniform"], "seeds": [2], "config": config}).json()
        run = wait_experiment(c, exp["id"])["runs"][0]
        url = f"/runs/{run['id']}/control_steps"
        response = c.get(url)  # parquet by default
        assert response.status_code == 200 and response.headers["content-type"] == "application/vnd.apache.parquet"
        served = pq.read_table(io.BytesIO(response.content))
        csv = pacsv.read_csv(io.BytesIO(c.get(url, params={"format": "csv"}).content))
        rows = c.get(url, params={"format": "json"}).json()
        middle = pq.read_table(io.BytesIO(c.get(url, params={"episode_from": 1, "episode_to": 1}).content))
        beyond = c.get(url, params={"format": "json", "episode_from": 3}).json()
    server.stop()
    spec = JobSpec(run["id"], "uniform", ExperimentConfig(**config, seed=2))
    produced = pa.concat_tables([r.control_steps for r in run_job(spec)])
    assert served.num_rows == 3 * 4 * 20 and served.equals(produced)
    catalog = Catalog(server.data_dir / "sanex.duckdb", read_only=True)
    try:
        assert served.equals(catalog.control_steps_table(run["id"]))
    finally:
        catalog.close()
    assert csv.cast(served.schema).equals(served) and rows == served.to_pylist()
    assert middle.equals(served.filter(pc.equal(served["episode"], 1))) and beyond == []


def test_a_run_recording_holds_what_duckdb_holds(client, server, experiment, tmp_path, rerun_env):
    run = run_of(experiment, "pca")
    path = tmp_path / "run.rrd"
    response = client.get(f"/runs/{run['id']}/recording.rrd")
    assert response.status_code == 200 and response.headers["content-type"] == "application/vnd.rerun.rrd"
    # streamed as it is built: its length is not known before the end
    assert response.headers["transfer-encoding"] == "chunked" and "content-length" not in response.headers
    path.write_bytes(response.content)
    rrd.verify(path, rerun_env)
    grouped = rrd.by_entity(rrd.chunks(path))
    pairs = client.get(f"/runs/{run['id']}/pairs", params={"format": "json"}).json()
    assert rrd.rows(grouped, "/end_effector/trail") == len(pairs) == 40
    joints = [p for p in grouped if p.startswith("/robot/joints/")]
    assert len(joints) == 7 and all(rrd.rows(grouped, j) == 40 * 20 for j in joints)
    assert rrd.rows(grouped, "/latent/pairs", static=True) >= 1 and any(p.startswith("/metrics/") for p in grouped)
    for timeline in ("sim_time", "step", "episode"):
        values = rrd.timeline(grouped, "/end_effector/trail", timeline)
        assert len(values) == 40 and np.all(np.diff(values) >= 0)
    # `sanex record` writes the same recording from the command line.
    out = tmp_path / "cli.rrd"
    proc = subprocess.run(
        [SANEX, "record", run["id"], "-o", str(out), "--url", server.url], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    cli = rrd.by_entity(rrd.chunks(out))
    assert {p: rrd.rows(grouped, p) for p in grouped} == {p: rrd.rows(cli, p) for p in grouped}


def test_an_experiment_recording_puts_each_run_under_its_own_path(client, experiment, tmp_path, rerun_env):
    path = tmp_path / "exp.rrd"
    response = client.get(f"/experiments/{experiment['id']}/recording.rrd")
    assert response.headers["transfer-encoding"] == "chunked" and "content-length" not in response.headers
    path.write_bytes(response.content)
    rrd.verify(path, rerun_env)
    grouped = rrd.by_entity(rrd.chunks(path))
    for variant in VARIANTS:
        for seed in (0, 1):
            assert rrd.rows(grouped, f"/{variant}/seed_{seed}/end_effector/trail") == 40
    from rerun.chunk import RrdReader

    assert len(RrdReader(path).blueprints()) == 1


def test_a_running_run_is_followed_live_until_it_ends(client, tmp_path, rerun_env):
    config = {"episodes": 8, "steps_per_episode": 15}
    exp = client.post("/experiments", json={"name": "live", "variants": ["pca"], "seeds": [1], "config": config}).json()
    run_id = exp["runs"][0]["id"]
    wait_for(lambda: client.get(f"/runs/{run_id}").json()["episodes_done"] >= 1, what="a first episode")
    live = client.get(f"/runs/{run_id}/live").json()
    assert live["url"].startswith("rerun+http://127.0.0.1:") and live["run_id"] == run_id
    out = tmp_path / "follower"
    out.mkdir()
    follower = subprocess.Popen(
        [rrd.rerun_binary(), "download", live["url"], "-o", str(out)],
        env=rerun_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        seen_while_running = set()
        while client.get(f"/runs/{run_id}").json()["status"] == "running":
            files = list(out.glob("*.rrd"))
            points = rrd.trail_points(files[0]) if files else None
            if points:
                seen_while_running.add(points)
            time.sleep(0.2)
        assert client.get(f"/runs/{run_id}").json()["status"] == "succeeded"
        total = 8 * 15
        wait_for(
            lambda: (files := list(out.glob("*.rrd"))) and rrd.trail_points(files[0]) == total,
            timeout=30,
            what="every episode at the follower",
        )
        assert any(p < total for p in seen_while_running)  # it grew while the run went on
        assert client.get(f"/runs/{run_id}/live").status_code == 409  # ended: download the recording instead
    finally:
        follower.terminate()
        follower.wait(timeout=10)


def test_every_config_field_and_pairs_column_says_what_it_holds_and_in_which_unit(client, experiment):
    """The OpenAPI document describes every config field (with units where there are any) and
    every pairs column, and the Parquet export carries each column's description."""
    schema = client.get("/openapi.json").json()
    config = schema["components"]["schemas"]["ExperimentSettings"]["properties"]
    assert all(field.get("description") for field in config.values())
    assert "degrees per second" in config["velocity_limit_deg_s"]["description"]
    assert "N·m" in config["max_joint_force"]["description"]
    pairs_doc = schema["paths"]["/runs/{run_id}/pairs"]["get"]["responses"]["200"]["description"]
    for column in ("q1", "dq7", "a3", "ee_z", "log_density"):
        assert f"`{column}`" in pairs_doc
    run_id = run_of(experiment, "pca")["id"]
    table = pq.read_table(io.BytesIO(client.get(f"/runs/{run_id}/pairs", params={"format": "parquet"}).content))
    descriptions = {f.name: (f.metadata or {}).get(b"description", b"").decode() for f in table.schema}
    assert descriptions["q1"] == "joint 1 position, rad" and descriptions["dq2"] == "joint 2 velocity, rad/s"
    assert descriptions["ee_x"].endswith(", m") and all(descriptions.values())
