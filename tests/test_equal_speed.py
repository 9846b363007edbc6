"""Novelty against random motion at the same speed (evaluation/equal_speed.py): the interpolation
and its comparison on numbers computed by hand, a family at one speed and a novelty variant outside
a family's range, and the section, verdict and figure of a report of tiny real runs."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import pytest
from scipy import stats

from evaluation.equal_speed import Measured, bracket, equal_speed_section, interpolated_comparison
from evaluation.models import CoverageMetrics, Report, SeedStat, SweepSpec
from evaluation.report import evaluate_experiment
from evaluation.statistics import compare, contrast, seed_stat
from evaluation.verdicts import compare_seeds
from service.artifacts.plots import EQUAL_SPEED_FIGURE, FIGURE_NAMES, PLACEHOLDER_ID, figure_names, figures
from service.artifacts.rendering import render_html, render_markdown
from tests.helpers.runs import tiny_config, tiny_run
from tests.helpers.server import wait_experiment, wait_report

CLAIM = "Novelty search explores more than random motion at the same speed"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SLOW_SPEED = 1.0  # deg/s: max_speed's second speed, far below any novelty variant's mean |a|


# --------------------------------------------------------------------------- the math by hand


@pytest.mark.parametrize(
    ("xs", "x", "expected"),
    [
        ([2.0, 4.0, 8.0], 3.0, (0, 1, 0.5)),
        ([2.0, 4.0, 8.0], 7.0, (1, 2, 0.75)),
        ([2.0, 4.0, 8.0], 2.0, (0, 1, 0.0)),  # at a speed run: that speed alone
        ([2.0, 4.0, 8.0], 8.0, (1, 2, 1.0)),
        ([2.0, 2.0, 4.0], 2.0, (0, 1, 0.0)),  # two speeds of the same mean |a|
        ([2.0, 4.0, 8.0], 1.9, None),  # below the range: no extrapolation
        ([2.0, 4.0, 8.0], 8.1, None),
        ([2.0], 2.0, None),  # one speed
    ],
)
def test_bracket_finds_the_two_speeds_around_a_mean_speed_and_the_weight_of_the_faster(xs, x, expected):
    assert bracket(xs, x) == expected


def test_the_interpolated_comparison_by_hand():
    # novelty mean 11 (s^2 = 2), the speeds around it 5 (s^2 = 2) and 10 (s^2 = 8), t = 0.25.
    novelty, lower, upper, t = [10.0, 12.0], [4.0, 6.0], [8.0, 12.0], 0.25
    got = interpolated_comparison(novelty, lower, upper, t)
    control_var = 0.75**2 * 2 / 2 + 0.25**2 * 8 / 2  # 0.8125
    se2 = 2 / 2 + control_var  # 1.8125
    df = se2**2 / (1.0**2 + (0.75**2 * 1.0) ** 2 + (0.25**2 * 4.0) ** 2)  # each term^2 / (n - 1)
    pooled_sd = math.sqrt((2 + 2 + 8) / 3)  # 2
    assert got.control == pytest.approx(6.25) and got.control_se == pytest.approx(math.sqrt(control_var))
    assert got.difference == pytest.approx(4.75) and got.difference_se == pytest.approx(math.sqrt(se2))
    assert got.df == pytest.approx(df)
    half = stats.t.ppf(0.975, df) * math.sqrt(se2)
    assert got.ci95 == pytest.approx([4.75 - half, 4.75 + half])
    assert got.p_value == pytest.approx(stats.t.sf(4.75 / math.sqrt(se2), df))
    assert got.hedges_g == pytest.approx(4.75 / pooled_sd * (1 - 3 / (4 * 3 - 1)))
    assert (got.spread, got.exceeds_spread, got.verdict) == (pytest.approx(2 * pooled_sd), True, "higher")
    assert (got.n_novelty, got.n_control) == (2, 4)


def test_at_a_speed_run_the_comparison_is_the_two_group_one_of_the_coverage_table_and_the_verdicts():
    novelty, at, other = [10.0, 12.0, 13.0], [7.0, 9.0], [1.0, 30.0]
    got = interpolated_comparison(novelty, at, other, 0.0)
    assert got.control == 8.0 and got.n_control == 2  # the other speed has no weight
    difference, g, p, ci = compare_seeds(novelty, at)
    assert (got.difference, got.hedges_g, got.p_value, got.ci95) == (difference, g, p, ci)
    two = compare(seed_stat(novelty), seed_stat(at))
    assert (got.difference, got.spread, got.exceeds_spread, got.verdict) == (
        two.difference,
        two.spread,
        two.exceeds_spread,
        two.verdict,
    )


def test_a_contrast_with_one_seed_in_a_group_has_an_estimate_only():
    got = contrast(([3.0, 5.0], [1.0]), (1.0, -1.0))
    assert got.estimate == 3.0 and (got.se, got.df, got.pooled_sd, got.p_value, got.ci95) == (None,) * 5


def test_a_contrast_of_groups_without_spread_has_no_effect_size_and_stays_valid_json():
    """Every seed equal on both sides (a saturated count, a control at a fixed speed): the
    difference is certain, and an effect in units of a standard deviation of 0 is no number."""
    got = contrast(([4.0, 4.0, 4.0], [2.0, 2.0]), (1.0, -1.0))
    assert (got.estimate, got.se, got.df, got.pooled_sd, got.hedges_g) == (2.0, 0.0, None, 0.0, None)
    assert (got.p_value, got.ci95) == (0.0, [2.0, 2.0])
    difference, g, p, ci = compare_seeds([4.0, 4.0], [4.0, 4.0])
    assert (difference, g, p, ci) == (0.0, None, 1.0, [0.0, 0.0])
    json.dumps({"hedges_g": g}, allow_nan=False)


# --------------------------------------------------------------------------- the section on hand-made coverage


def measured(run_id: str, mean_abs: float, cells: int, setting: float | None = None) -> Measured:
    coverage = CoverageMetrics(
        n_pairs=100,
        joint_grid_cells=cells,
        ee_voxels=cells // 2,
        knn_entropy=None,  # too few distinct pairs: that measure is left out
        mean_abs_action_deg_s=mean_abs,
        smoothness=None,
    )
    return Measured(run_id, coverage, setting)


def stat(section_stat: SeedStat) -> tuple:
    return section_stat.mean, section_stat.sd, section_stat.n


def test_the_section_interpolates_each_family_at_the_novelty_variants_mean_speed():
    novelty = {"autoencoder": [measured("ae-0", 7.0, 40), measured("ae-1", 9.0, 44)]}  # mean |a| 8
    families = {
        "max_speed": [  # mean |a| 6 and 10: t = 0.5
            measured("m6-0", 6.0, 20, 6.0),
            measured("m6-1", 6.0, 24, 6.0),
            measured("m10-0", 10.0, 30, 10.0),
            measured("m10-1", 10.0, 38, 10.0),
        ]
    }
    section = equal_speed_section(novelty, families, 200)
    (family,) = section.families
    assert [s.setting for s in family.speeds] == [6.0, 10.0] and family.knob == "max_speed_deg_s"
    assert stat(family.speeds[1].measures.joint_grid_cells) == (34.0, pytest.approx(math.sqrt(32)), 2)
    (pair,) = section.comparisons
    assert (pair.variant, pair.control, pair.mean_abs_action_deg_s) == ("autoencoder", "max_speed", 8.0)
    assert (pair.bracket, pair.weight) == ([6.0, 10.0], 0.5)
    assert set(pair.measures) == {"joint_grid_cells", "ee_voxels"}  # no k-NN entropy anywhere
    cells = pair.measures["joint_grid_cells"]
    assert cells.control == 0.5 * 22 + 0.5 * 34 and cells.difference == 42 - 28
    assert section.notes == []


def test_a_family_at_one_speed_and_a_novelty_variant_outside_a_range_are_sentences_not_comparisons():
    novelty = {"pca": [measured("pca-0", 9.5, 40), measured("pca-1", 9.9, 44)]}  # mean |a| 9.7
    families = {
        "max_speed": [measured("m6-0", 6.0, 20, 6.0), measured("m8-0", 8.0, 30, 8.0)],
        "ou": [measured("ou-0", 5.0, 25, 1.0), measured("ou-1", 5.2, 27, 1.0)],
    }
    section = equal_speed_section(novelty, families, 50)
    (pair,) = section.comparisons  # ou is at one speed: no pair
    assert (pair.control, pair.bracket, pair.weight, pair.measures) == ("max_speed", None, None, {})
    assert section.notes == [
        "PCA's mean |a| (9.7 deg/s) lies outside Max speed's range (6-8 deg/s over its speeds): no comparison "
        "at equal speed (no extrapolation).",
        "OU noise ran at one speed only (ou_noise_scale = 1): a comparison at equal speed needs two.",
    ]


def test_the_figure_exists_where_the_grid_sweeps_a_controls_speed_knob():
    assert figure_names(()) == FIGURE_NAMES
    assert EQUAL_SPEED_FIGURE not in figure_names({"cma_popsize": [8, 16]})
    for knob in ("max_speed_deg_s", "ou_noise_scale", "pink_noise_scale"):
        assert figure_names({knob: [1.0, 2.0]})[-1] == EQUAL_SPEED_FIGURE


# --------------------------------------------------------------------------- a report of tiny real runs


@pytest.fixture(scope="module")
def speed_runs():
    """The autoencoder and OU noise at their defaults, and max_speed at the velocity limit and at SLOW_SPEED."""
    runs, points = [], {}
    for seed in (0, 1):
        for variant, point in (
            ("autoencoder", {}),
            ("ou", {}),
            ("max_speed", {}),
            ("max_speed", {"max_speed_deg_s": SLOW_SPEED}),
        ):
            run_id = f"{variant}-{seed}" + ("-slow" if point else "")
            runs.append(tiny_run(run_id, variant, tiny_config(seed, **point)))
            points[run_id] = point
    sweep = SweepSpec(fields=["max_speed_deg_s"], mode="one_at_a_time", points=points, reference_point={})
    return runs, sweep


@pytest.fixture(scope="module")
def speed_evaluation(speed_runs):
    runs, sweep = speed_runs
    return evaluate_experiment(runs, [1, 3], sweep=sweep)


def test_a_report_with_max_speed_at_two_speeds_compares_novelty_at_its_own_speed(speed_runs, speed_evaluation):
    report = speed_evaluation.report
    section = report.equal_speed
    assert section is not None and section.checkpoint == 3
    max_speed, ou = section.families  # table order
    assert (max_speed.variant, [s.setting for s in max_speed.speeds]) == ("max_speed", [SLOW_SPEED, 10.0])
    assert (ou.variant, [s.setting for s in ou.speeds]) == ("ou", [1.0])
    assert (
        "OU noise ran at one speed only (ou_noise_scale = 1): a comparison at equal speed needs two." in section.notes
    )
    # Each speed's stats are those of its runs' own coverage, as the report's per-run metrics have it.
    for speed in max_speed.speeds:
        cells = [
            e.joint_grid_cells for r in speed.mean_abs_action_deg_s.run_ids for e in report.runs[r] if e.checkpoint == 3
        ]
        assert speed.measures.joint_grid_cells.mean == pytest.approx(sum(cells) / len(cells))
    (pair,) = section.comparisons
    x = section.novelty["autoencoder"].mean_abs_action_deg_s.mean
    xs = [s.mean_abs_action_deg_s.mean for s in max_speed.speeds]
    assert xs[0] < x < xs[1] and pair.weight == pytest.approx((x - xs[0]) / (xs[1] - xs[0]))
    ys = [s.measures.joint_grid_cells.mean for s in max_speed.speeds]
    cells = pair.measures["joint_grid_cells"]
    assert cells.control == pytest.approx((1 - pair.weight) * ys[0] + pair.weight * ys[1])
    assert cells.difference == pytest.approx(
        section.novelty["autoencoder"].measures.joint_grid_cells.mean - cells.control
    )

    (verdict,) = [v for v in report.verdicts if v.claim == CLAIM]
    assert (verdict.source, verdict.checkpoint) == ("ours", 3)
    assert [(e.a, e.b, e.difference) for e in verdict.evidence] == [
        ("Autoencoder", "Max speed at the same mean |a|", c.difference) for c in pair.measures.values()
    ]
    assert verdict.verdict != "not testable"
    served = json.loads(
        json.dumps(report.model_dump(mode="json"), allow_nan=False)
    )  # as the experiment stage stores it
    assert list(served)[-1] == "equal_speed" and Report.model_validate(served) == report

    markdown = render_markdown(report)
    assert "## Equal speed after 3 episodes: the controls at each speed" in markdown
    assert "| max_speed_deg_s = 1 |" in markdown and CLAIM in markdown
    assert "## Equal speed after 3 episodes: joint cells (4/joint), novelty against the controls" in markdown

    png = figures(speed_evaluation.figures, names=[EQUAL_SPEED_FIGURE])[EQUAL_SPEED_FIGURE]
    svg = figures(speed_evaluation.figures, "svg", names=[EQUAL_SPEED_FIGURE])[EQUAL_SPEED_FIGURE]
    assert png.startswith(PNG_MAGIC)
    tree = ET.fromstring(svg)
    assert not [e for e in tree.iter() if e.get("id") == PLACEHOLDER_ID]
    assert figure_names(report.sweep.fields)[-1] == EQUAL_SPEED_FIGURE  # the figures the service renders
    page = render_html(report, {EQUAL_SPEED_FIGURE: png})
    assert page.index('<figure id="equal_speed">') > page.index("Equal speed after 3 episodes: the controls")


def test_without_controls_at_two_speeds_the_report_has_no_equal_speed_section_or_verdict(speed_runs):
    runs, _ = speed_runs
    report = evaluate_experiment([r for r in runs if not r.run_id.endswith("-slow")], [1, 3]).report
    assert report.equal_speed is None and "equal_speed" not in report.model_dump(mode="json")
    assert CLAIM not in [v.claim for v in report.verdicts]
    assert "Equal speed" not in render_markdown(report)


@pytest.mark.slow
def test_the_service_serves_the_section_and_its_figure_of_a_speed_sweep(serve):
    server = serve(workers=2)
    body = {
        "name": "speed",
        "variants": ["pca", "max_speed"],
        "seeds": [0, 1],
        "config": {"episodes": 2, "steps_per_episode": 10, "cma_maxiter": 4, "cma_popsize": 8},
        "grid": {"max_speed_deg_s": [SLOW_SPEED]},
        "grid_mode": "one_at_a_time",
    }
    with server.client() as client:
        exp = client.post("/experiments", json=body).json()
        assert len(exp["runs"]) == 2 * 3  # pca once a seed: it does not read the knob
        wait_experiment(client, exp["id"], 300)
        report = wait_report(client, exp["id"]).json()
        png = client.get(f"/experiments/{exp['id']}/figures/{EQUAL_SPEED_FIGURE}.png")
        svg = client.get(f"/experiments/{exp['id']}/figures/{EQUAL_SPEED_FIGURE}.svg")
        html = client.get(f"/experiments/{exp['id']}/report", params={"format": "html"}).text
    assert [f["variant"] for f in report["equal_speed"]["families"]] == ["max_speed"]
    assert CLAIM in [v["claim"] for v in report["verdicts"]]
    assert png.status_code == 200 and png.content.startswith(PNG_MAGIC)
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    assert f'<figure id="{EQUAL_SPEED_FIGURE}">' in html
