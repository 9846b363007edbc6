"""service.reports: Markdown and self-contained HTML of an experiment report, and its PNG figures."""

from __future__ import annotations

import base64
import re
from html.parser import HTMLParser

import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from evaluation.data import run_data_from_results
from evaluation.report import evaluate_experiment, experiment_report
from service.reports import FIGURE_NAMES, figures, render_html, render_markdown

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
    cell = report.table_5_6.rows[1].cells["pca"]
    assert f"{cell.mean:.4g} ± {cell.variance:.3g}" in md
    cell = report.table_5_2.rows[0].cells["baseline_ae"]
    assert f"{cell.mean[2]:.4g} ± {cell.variance[2]:.3g}" in md
    cell = next(c for c in report.table_5_3.rows[1].cells if c.label == "BL on PCA")
    assert f"{cell.mean:.4g} ± {cell.variance:.3g}" in md
    voxels = report.coverage.rows[1].variants["max_speed"].ee_voxels
    assert f"{voxels.mean:.4g} ± {voxels.variance:.3g}" in md
    # every table row has as many cells as its header
    for block in re.findall(r"(\|.*\|\n\|(?:---\|)+\n(?:\|.*\|\n)+)", md):
        lines = block.strip().split("\n")
        widths = {len(re.split(r"(?<!\\)\|", line)) for line in lines}
        assert len(widths) == 1, lines[0]


def test_markdown_of_one_seed_says_not_available(runs):
    one = [r for r in runs if r.seed == 0 and r.variant in ("baseline", "pca")]
    md = render_markdown(experiment_report(one, [2]))
    assert "± n/a" in md and "± 0 " not in md
    assert "Table 5.6" in md and "## Table 5.3 (autoencoder)" in md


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
    page = render_html(report, figs, "<script>alert(1)</script> & co")
    assert "<script>" not in page
    assert "<h1>Experiment report: &lt;script&gt;alert(1)&lt;/script&gt; &amp; co</h1>" in page
