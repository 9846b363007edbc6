"""service.artifacts.rendering and service.artifacts.plots: Markdown and self-contained HTML of an experiment report,
its figures as PNG and SVG, their routes and `sanex report`."""

from __future__ import annotations

import base64
import dataclasses
import io
import re
import subprocess
import xml.etree.ElementTree as ET
from html.parser import HTMLParser

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from PIL import Image

from engine.config import ExperimentConfig
from engine.records import CMD, DQ, Q
from engine.runner import JobSpec, run_job
from evaluation.data import run_data_from_results
from evaluation.figure_data import control_window, first_dimension_codes, window_run
from evaluation.fitted_encoders import own_encoder
from evaluation.models import ReportHeader
from evaluation.report import evaluate_experiment, experiment_report
from service.artifacts.plots import FIGURE_DPI, FIGURE_NAMES, PLACEHOLDER_ID, figure_names, figures, loss_episodes
from service.artifacts.rendering import column_decimals, fixed, render_html, render_markdown
from tests.helpers.server import SANEX, wait_experiment, wait_for, wait_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CHECKPOINTS = [1, 3]
TRAJECTORY_FIGURES = ("unblended_trajectory", "blended_trajectory")


def make_run(variant: str, seed: int):
    """A tiny real run: its RunData and the control steps it produced."""
    config = ExperimentConfig(
        episodes=3,
        steps_per_episode=10,
        seed=seed,
        cma_maxiter=4,
        cma_popsize=8,
        ae_epochs=3,
        pca_window_episodes=2,
        kde_window_episodes=2,
    )
    run_id = f"{variant}-{seed}"
    results = list(run_job(JobSpec(run_id, variant, config)))
    return run_data_from_results(run_id, variant, config, results), pa.concat_tables([r.control_steps for r in results])


@pytest.fixture(scope="module")
def made():
    return {f"{v}-{s}": make_run(v, s) for v in ("baseline", "pca", "autoencoder", "max_speed") for s in (0, 1)}


@pytest.fixture(scope="module")
def runs(made):
    return [run for run, _ in made.values()]


@pytest.fixture(scope="module")
def evaluation(runs):
    return evaluate_experiment(runs, CHECKPOINTS)


@pytest.fixture(scope="module")
def report(evaluation):
    return evaluation.report


@pytest.fixture(scope="module")
def inputs(evaluation, made):
    """The figures' inputs as the service builds them: with the window of the stored control steps."""
    run = window_run(evaluation.figures.first_runs)
    return dataclasses.replace(evaluation.figures, control_window=control_window(run, made[run.run_id][1]))


@pytest.fixture(scope="module")
def figs(inputs):
    return figures(inputs)


@pytest.fixture(scope="module")
def svgs(inputs):
    return figures(inputs, "svg")


class Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images: list[dict] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs))


def test_markdown_has_the_tables_and_the_report_numbers(report):
    md = render_markdown(report)
    for heading in (
        "## Table 5.2",
        "## Table 5.3 (autoencoder)",
        "## Table 5.3 (PCA)",
        "## Table 5.6",
        "## Shared encoder",
        "## Coverage after 3 episodes",
        "smarter or only faster?",
    ):
        assert heading in md
    for label in (
        "Autoencoder",
        "Baseline - AE",
        "Baseline - PCA",
        "Max speed - AE",
        "AE on AE",
        "PCA on AE",
        "BL on AE",
        "AE on PCA",
        "BL on PCA",
    ):
        assert f" {label} |" in md
    # Each column's numbers: mean ± sample sd with the decimals that give its largest mean three
    # significant digits.
    pca_56 = [row.cells["pca"] for row in report.table_5_6.rows]
    d = column_decimals([c.mean for c in pca_56])
    assert f"{fixed(pca_56[1].mean, d)} ± {fixed(pca_56[1].sd, d)}" in md
    bl_ae = [row.cells["baseline_ae"] for row in report.table_5_2.rows]
    d = column_decimals([m for c in bl_ae for m in c.mean])
    assert f"{fixed(bl_ae[0].mean[2], d)} ± {fixed(bl_ae[0].sd[2], d)}" in md
    voxels = {v: m.ee_voxels for v, m in report.coverage.rows[1].variants.items()}  # one table's column
    d = column_decimals([s.mean for s in voxels.values()])
    assert f"{fixed(voxels['max_speed'].mean, d)} ± {fixed(voxels['max_speed'].sd, d)}" in md
    assert "± n/a" not in md and "mean ± sample standard deviation over seeds (n = 2)" in md
    # The comparisons' differences too: signed, with their column's decimals, never e-notation.
    versus = {v: c.joint_grid_cells for v, c in report.coverage.rows[1].vs_baseline.items()}
    d = column_decimals([c.difference for c in versus.values()])
    assert f"| {fixed(versus['autoencoder'].difference, d, signed=True)} ({versus['autoencoder'].verdict}) |" in md
    tables = md[md.index("## Table 5.2") :]  # the verdicts' effect sizes may be huge: 3 digits there
    e_notation = re.search(r"\de[+-]\d", tables)
    assert e_notation is None, tables[e_notation.start() - 100 : e_notation.end() + 20]
    # every table row has as many cells as its header
    for block in re.findall(r"(\|.*\|\n\|(?:---\|)+\n(?:\|.*\|\n)+)", md):
        lines = block.strip().split("\n")
        widths = {len(re.split(r"(?<!\\)\|", line)) for line in lines}
        assert len(widths) == 1, lines[0]


def test_column_decimals_and_fixed_by_hand():
    assert column_decimals([8.66, 0.5]) == 2 and fixed(0.5, 2) == "0.50"
    assert column_decimals([123.4, 5.0]) == 0 and fixed(5.0, 0) == "5"
    assert column_decimals([0.00123, None]) == 5 and fixed(0.00123, 5) == "0.00123"
    assert column_decimals([12345.0]) == -2 and fixed(12345.0, -2) == "12300"
    assert column_decimals([None, 0.0]) == 2 and fixed(None, 2) == "n/a"
    assert fixed(1751.0, -1, signed=True) == "+1750" and fixed(-8.94, 1, signed=True) == "-8.9"


def test_markdown_of_one_seed_says_n_1_once_and_shows_no_spread(runs):
    one = [r for r in runs if r.seed == 0 and r.variant in ("baseline", "pca")]
    md = render_markdown(experiment_report(one, [2]))
    assert md.count("n = 1") == 1 and "±" not in md.split("Choices:")[1]
    assert "Table 5.6" in md and "## Table 5.3 (autoencoder)" in md


def test_the_thesis_form_shows_variances_and_says_so(report):
    md = render_markdown(report, spread="variance")
    assert "mean ± sample variance (the thesis' form) over seeds (n = 2)" in md
    pca_56 = [row.cells["pca"] for row in report.table_5_6.rows]
    d = column_decimals([c.mean for c in pca_56])
    assert f"{fixed(pca_56[1].mean, d)} ± {fixed(pca_56[1].variance, d)}" in md
    coverage = md.split("## Coverage after 3 episodes")[1]
    assert "sample standard deviation" in coverage.split("\n\n")[1]  # coverage keeps the sd


def test_a_report_without_novelty_variants_leaves_table_5_6_out_and_says_why(runs):
    md = render_markdown(experiment_report([r for r in runs if r.variant in ("baseline", "max_speed")], [2]))
    assert "## Table 5.6" not in md and "Table 5.6 is left out" in md


def test_html_inlines_every_figure_as_a_valid_png(report, figs):
    assert tuple(figs) == FIGURE_NAMES
    page = render_html(report, figs)
    assert page.startswith("<!DOCTYPE html>") and "Table 5.2" in page and "BL on PCA" in page
    assert "http://" not in page and "https://" not in page  # self-contained
    parser = Images()
    parser.feed(page)
    assert len(parser.images) == len(FIGURE_NAMES)
    for image in parser.images:
        assert image["alt"]
        prefix = "data:image/png;base64,"
        assert image["src"].startswith(prefix)
        data = base64.b64decode(image["src"][len(prefix) :], validate=True)
        assert data.startswith(PNG_MAGIC) and len(data) > 1000


def test_figures_work_without_autoencoder_runs(runs):
    some = [r for r in runs if r.variant in ("baseline", "pca")]
    figs = figures(evaluate_experiment(some, [2]).figures)
    assert tuple(figs) == FIGURE_NAMES and all(f.startswith(PNG_MAGIC) for f in figs.values())
    svgs = figures(evaluate_experiment(some, [2]).figures, "svg")
    placeholders = {name for name, svg in svgs.items() if has_placeholder(svg)}
    assert placeholders == {"latent_dimension_1", "autoencoder_loss", *TRAJECTORY_FIGURES}  # no AE run, no window


def test_html_shows_the_experiments_name_as_text(report, figs):
    header = ReportHeader(
        experiment_id="e1",
        name="<script>alert(1)</script> & co",
        created="2026-12-17T12:00:00+00:00",
        config_changes={"episodes": "3"},
        code_versions=["abc"],
        package_versions={"numpy": "2"},
    )
    page = render_html(report, figs, header)
    assert "<script>" not in page
    assert "<h1>Experiment report: &lt;script&gt;alert(1)&lt;/script&gt; &amp; co</h1>" in page
    assert "id e1, created 2026-12-17T12:00:00+00:00" in page and "except episodes = 3" in page


def has_placeholder(svg: bytes) -> bool:
    return any(e.get("id") == PLACEHOLDER_ID for e in ET.fromstring(svg).iter())


def png_dpi(png: bytes) -> tuple[float, float]:
    return Image.open(io.BytesIO(png)).info["dpi"]


def assert_valid_svg(svg: bytes) -> None:
    root = ET.fromstring(svg)
    assert root.tag == "{http://www.w3.org/2000/svg}svg", root.tag
    assert float(root.get("width").removesuffix("pt")) > 100


def test_every_figure_is_a_valid_svg_and_a_png_of_200_dpi_drawn_from_the_data(figs, svgs):
    assert tuple(svgs) == FIGURE_NAMES
    for name in FIGURE_NAMES:
        assert_valid_svg(svgs[name])
        assert not has_placeholder(svgs[name]), name  # this experiment has what every figure needs
        assert figs[name].startswith(PNG_MAGIC)
        assert min(png_dpi(figs[name])) >= FIGURE_DPI - 0.01, name  # pHYs stores whole pixels per metre
    with pytest.raises(ValueError, match="unknown figure format"):
        figures(None, "gif")


@pytest.mark.parametrize(
    "checkpoints, episodes",
    [
        ([50, 100, 150, 200], [1, 2, 150, 200]),
        ([200], [1, 2, 150, 200]),
        ([50, 100, 150, 250], [1, 2, 150, 200]),
        ([160, 180], [1, 2, 150, 180]),
        ([5, 10, 15, 20], [1, 2, 20]),
        ([1, 3], [1, 2, 3]),
        ([2], [1, 2]),
        ([1], [1]),
    ],
)
def test_fig_5_7_shows_the_losses_after_the_episodes_nearest_1_2_150_and_200(checkpoints, episodes):
    assert loss_episodes(checkpoints) == episodes


def test_figs_4_1_and_4_2_show_the_stored_control_steps_of_the_first_decision_steps(inputs, made):
    window = inputs.control_window
    run, stored = made[window.run_id]
    assert (window.variant, window.seed) == ("baseline", 0) and window.steps == 3
    rows = stored.filter(pc.and_(pc.equal(stored["episode"], 0), pc.less(stored["step"], 3)))
    per = run.config.control_steps_per_decision
    assert rows.num_rows == 3 * per
    for names, values in ((Q, window.position), (DQ, window.velocity), (CMD, window.commanded)):
        np.testing.assert_array_equal(values, np.column_stack([rows.column(c).to_numpy() for c in names]))
    np.testing.assert_array_equal(window.actions, run.pairs[:3, 14:])
    # Eq. 4.1: each decision step's commands run from the measured velocity at its start to its action
    np.testing.assert_allclose(window.commanded[per - 1 :: per], window.actions)
    changes = np.abs(window.actions[0] - window.start[7:]) + np.abs(np.diff(window.actions, axis=0)).sum(axis=0)
    assert window.joint == int(np.argmax(changes))


def test_fig_5_1_is_dimension_1_of_the_autoencoder_run_on_its_own_encoder(evaluation, runs):
    codes = evaluation.figures.first_dimension
    run = next(r for r in runs if r.variant == "autoencoder" and r.seed == 0)
    assert (codes.run_id, codes.episodes, codes.dimension) == (run.run_id, 3, 0)  # 50 episodes, or all if fewer
    np.testing.assert_array_equal(codes.codes, own_encoder(run, 3).encode(run.data(3))[:, 0])
    assert first_dimension_codes(evaluation.figures.first_runs, [2]).episodes == 2
    baseline = next(r for r in runs if r.variant == "baseline")
    assert first_dimension_codes({"baseline": baseline}, [2]) is None


# -- through the service ---------------------------------------------------------------------------

TINY = {"episodes": 3, "steps_per_episode": 6, "cma_maxiter": 3, "cma_popsize": 6, "ae_epochs": 2}


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


@pytest.fixture(scope="module")
def experiment(server):
    with server.client() as c:
        body = {"name": "figures", "variants": ["baseline", "autoencoder"], "seeds": [0], "config": TINY}
        exp = wait_experiment(c, c.post("/experiments", json=body).json()["id"])
        assert wait_report(c, exp["id"]).status_code == 200  # its evaluation jobs stored every figure with it
    assert exp["status"] == "succeeded"
    return exp


@pytest.mark.slow  # renders every figure in both formats
def test_the_figure_routes_serve_every_figure_as_svg_and_as_png_of_200_dpi(client, experiment):
    base = f"/experiments/{experiment['id']}/figures"
    for name in FIGURE_NAMES:
        svg = client.get(f"{base}/{name}.svg")
        assert svg.status_code == 200 and svg.headers["content-type"] == "image/svg+xml", svg.text
        assert_valid_svg(svg.content)
        assert not has_placeholder(svg.content), name  # Figs. 4.1, 4.2 from the control steps the service stored
        png = client.get(f"{base}/{name}.png")
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert min(png_dpi(png.content)) >= FIGURE_DPI - 0.01
        assert client.get(f"{base}/{name}.svg").content == svg.content  # served from the cache
    for path in (f"{base}/nope.svg", f"{base}/nope.png", f"{base}/end_effector.gif"):
        assert client.get(path).status_code == 404
    assert client.get(f"{base}/end_effector.svg", params={"checkpoints": "9"}).status_code == 422


class Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.links += [v for k, v in attrs if k in ("src", "href", "srcset", "data", "poster") and v is not None]


@pytest.mark.slow  # renders every figure
def test_sanex_report_writes_one_self_contained_html_file(server, experiment, tmp_path):
    out = tmp_path / "report.html"
    out.write_text("an older report")
    command = [SANEX, "report", experiment["id"], "--format", "html", "-o", str(out), "--url", server.url]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    page = out.read_text()
    assert page.startswith("<!DOCTYPE html>") and "Table 5.2" in page  # the older file is replaced
    parser = Links()
    parser.feed(page)
    assert len(parser.links) >= len(FIGURE_NAMES)
    assert all(link.startswith(("data:", "#")) for link in parser.links), [x[:40] for x in parser.links]
    assert "url(" not in page and "@import" not in page
    md, figures = tmp_path / "report.md", tmp_path / "figures"
    proc = subprocess.run(
        [*command[:3], "--format", "md", "-o", str(md), "--figures", str(figures), "--url", server.url],
        capture_output=True,
    )
    assert proc.returncode == 0 and md.read_text().startswith("# ")
    written = sorted(p.name for p in figures.iterdir())
    assert written == sorted(f"{name}.{ext}" for name in FIGURE_NAMES for ext in ("png", "svg"))
    served = httpx.get(f"{server.url}/experiments/{experiment['id']}/figures/end_effector.svg").content
    assert (figures / "end_effector.svg").read_bytes() == served
    proc = subprocess.run([*command[:3], "--figures", str(md), "--url", server.url], capture_output=True, text=True)
    assert proc.returncode == 2 and "--figures" in proc.stderr  # a file, not a directory


def test_sanex_report_of_an_unknown_experiment_exits_2_and_writes_nothing(server, tmp_path):
    out = tmp_path / "report.html"
    proc = subprocess.run(
        [SANEX, "report", "exp_nope", "--format", "html", "-o", str(out), "--url", server.url],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "exp_nope" in proc.stderr and not out.exists()


def test_the_headline_figure_is_each_runs_coverage_after_each_episode(evaluation, runs):
    from evaluation.data import default_joint_limits
    from evaluation.metrics import joint_grid_cells

    lower, upper = default_joint_limits()
    curves = evaluation.figures.coverage
    assert list(curves) == list(evaluation.report.variants)
    run = next(r for r in runs if r.variant == "pca" and r.seed == 1)
    by_hand = [joint_grid_cells(run.pairs[: run.rows(e), :7], lower, upper) for e in range(1, max(CHECKPOINTS) + 1)]
    assert curves["pca"][1].tolist() == by_hand  # seeds in order: 0, 1


def test_html_places_figures_beside_the_tables_they_illustrate(report, figs):
    page = render_html(report, figs)
    figures_at = {m.group(1): m.start() for m in re.finditer(r'<figure id="([^"]*)"', page)}
    headings = {m.group(1): m.start() for m in re.finditer(r"<h2>([^<]*)</h2>", page)}
    assert min(headings.values()) == headings["Verdicts"]
    first_table = min(pos for title, pos in headings.items() if title.startswith("Table 5.2"))
    assert headings["Verdicts"] < figures_at["coverage"] < first_table  # the headline, before the thesis' tables
    shared = headings[next(t for t in headings if t.startswith("Shared encoder"))]
    table_56 = headings[next(t for t in headings if t.startswith("Table 5.6"))]
    assert table_56 < figures_at["autoencoder_loss"] < shared
    assert figures_at["latent_density"] < table_56
    assert set(figures_at) == set(FIGURE_NAMES)  # every figure once


def test_one_figures_job_stores_every_figure_in_both_formats_and_one_job_the_report(tmp_path):
    """The figures and experiment stages are what a report costs once its runs' stages are
    stored: one job stores every figure as PNG and SVG, one the report, so the HTML and any
    figure come from the store; asking for the report again queues and computes nothing."""
    from service.jobs import evaluations
    from service.jobs.manager import JobManager
    from storage.catalog import Catalog
    from storage.queue import NewRun
    from storage.states import ACTIVE
    from workers.executors import InProcessExecutor

    config = ExperimentConfig(episodes=3, steps_per_episode=8)
    catalog = Catalog(tmp_path / "sanex.duckdb")
    try:
        experiment, _ = catalog.create_experiment(
            "stored",
            {},
            "hash",
            [NewRun(v, 0, config.model_dump(mode="json"), config.config_hash(), 3) for v in ("pca", "baseline")],
            code_version="x",
            package_versions={},
            max_attempts=1,
        )
        manager = JobManager(catalog, InProcessExecutor("test"), lease_seconds=600.0)

        def evaluated() -> evaluations.Target | None:
            if any(r.status in ACTIVE for r in catalog.list_runs(experiment.id)):
                return None
            target = evaluations.target(catalog, experiment.id)
            return target if evaluations.progress(catalog, target).status in ("succeeded", "failed") else None

        manager.start()  # its one slot runs the runs, then the evaluation jobs their ends queued
        try:
            target = wait_for(evaluated, 300, what="the evaluation")
        finally:
            manager.stop()
        jobs = catalog.evaluation_jobs(experiment.id)
        assert [j.stage for j in jobs].count("experiment") == [j.stage for j in jobs].count("figures") == 1
        assert all(j.status == "succeeded" and j.attempts == 1 for j in jobs)
        assert evaluations.stored_report(catalog, target) is not None
        for name in figure_names(()):
            assert evaluations.stored_figure(catalog, target, name, "png").startswith(PNG_MAGIC), name
            assert_valid_svg(evaluations.stored_figure(catalog, target, name, "svg"))
        assert manager.request_report(target).status == "succeeded"
        assert catalog.claim_evaluation("test", 600.0) is None  # nothing queued
        assert catalog.evaluation_jobs(experiment.id) == jobs  # no new job, no new attempt
    finally:
        catalog.close()


def test_the_verdicts_give_an_effect_size_range_only_where_the_sizes_differ(report):
    lines = [line for line in render_markdown(report).splitlines() if "Hedges' g" in line]
    assert lines and not any(re.search(r"Hedges' g (\S+) to \1\b", line) for line in lines)


def test_the_thesis_comparison_sets_the_reports_cells_beside_the_thesis_ones(report, tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "thesis_comparison.py"
    spec = importlib.util.spec_from_file_location("thesis_comparison", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    source = tmp_path / "report.json"
    source.write_text(json.dumps(report.model_dump(mode="json")))
    assert script.main([str(source)]) == 0
    out = capsys.readouterr().out
    ae = next(r for r in report.table_5_2.rows if r.checkpoint == CHECKPOINTS[-1]).cells["autoencoder"]
    assert f"| {CHECKPOINTS[-1]} | 1 | {script.ours(ae.model_dump(), 0)} | — |" in out  # no thesis value there
    cell = report.table_5_6.rows[0].cells["pca"]
    assert f"| {script.significant(cell.mean)} ± {script.significant(cell.sd)} | — |" in out
    with pytest.raises(SystemExit) as exit_info:
        script.main([str(tmp_path / "missing.json")])
    assert exit_info.value.code == 2
