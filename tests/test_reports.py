"""service.reports: Markdown and self-contained HTML of an experiment report, and its PNG figures."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser

import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from evaluation.data import run_data_from_results
from evaluation.models import ReportHeader
from evaluation.report import evaluate_experiment, experiment_report
from service.reports import FIGURE_NAMES, column_decimals, figures, fixed, render_html, render_markdown

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CHECKPOINTS = [1, 3]


def make_run(variant: str, seed: int):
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
    return run_data_from_results(run_id, variant, config, run_job(JobSpec(run_id, variant, config)))


@pytest.fixture(scope="module")
def runs():
    return [make_run(v, s) for v in ("baseline", "pca", "autoencoder", "max_speed") for s in (0, 1)]


@pytest.fixture(scope="module")
def evaluation(runs):
    return evaluate_experiment(runs, CHECKPOINTS)


@pytest.fixture(scope="module")
def report(evaluation):
    return evaluation.report


@pytest.fixture(scope="module")
def figs(evaluation):
    return figures(evaluation.figures)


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
