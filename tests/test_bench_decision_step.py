"""The benchmark's bookkeeping (benchmarks/bench_decision_step.py) on rows computed by hand:
how rounds are averaged and how the ratios are formed. The measurements themselves are the
benchmark's, not a test's."""

import json
import math

import pytest

from benchmarks.bench_decision_step import PARTS, mean_row, ratio, without_nan

EXTRA = ("fit_in_step", "fit_episode_end_amortised", "queries", "kernels", "episode_end_fit_s")


def measured(physics, fit, decide, actions, rss=500.0, load=(0.5, 1.0)):
    """A row as measure_steps + task_row give it (encode, density, search: parts of decide)."""
    row = {p: 0.0 for p in PARTS} | {k: 0.0 for k in EXTRA}
    row.update(
        physics=physics,
        fit=fit,
        decide=decide,
        search=decide,
        total=physics + fit + decide,
        actions=actions,
        peak_rss_mb=rss,
        load_average=list(load),
        variant="pca",
        impl="x",
    )
    return row


def test_mean_row_averages_the_rounds_and_keeps_them():
    a = measured(6.0, 0.0, 100.0, [[0.1]], rss=500.0, load=(0.2, 0.9))
    b = measured(8.0, 2.0, 120.0, [[0.2]], rss=700.0, load=(0.4, 1.1))
    row = mean_row([a, b])
    assert (row["physics"], row["fit"], row["decide"], row["total"]) == (7.0, 1.0, 110.0, 118.0)
    assert row["peak_rss_mb"] == 700.0 and row["load_average"] == [0.2, 1.1]
    assert row["actions"] == [[[0.1]], [[0.2]]] and row["per_round"] == [a, b]


def test_ratios_by_hand():
    # naive: physics 6 + fit 4 + decide 110 = 120 ms; fast: physics 9 + fit 1 + decide 2 = 12 ms
    slow = mean_row([measured(5.0, 4.0, 100.0, [[0.1]]), measured(7.0, 4.0, 120.0, [[0.3]])])
    fast = mean_row([measured(8.0, 1.0, 3.0, [[0.1]]), measured(10.0, 1.0, 1.0, [[0.3]])])
    r = ratio(slow, fast)
    assert r["decide"] == 55.0 and r["total"] == 10.0
    assert r["total_per_round"] == pytest.approx([109 / 12, 131 / 12])
    assert r["equal_physics"] == pytest.approx(120 / (6 + 1 + 2))  # the fast engine at the naive one's physics
    assert r["ceiling"] == 12.0  # a decision of zero cost: 120 / (9 + 1)
    assert r["identical_actions"] is True
    other = mean_row([measured(8.0, 1.0, 3.0, [[0.1]]), measured(10.0, 1.0, 1.0, [[0.4]])])
    assert ratio(slow, other)["identical_actions"] is False  # one round's actions differ
    assert ratio(slow, other, compare_actions=False)["identical_actions"] is None


def test_parts_not_measured_are_null_in_the_json():
    row = measured(9.0, 1.0, 3.0, [[0.1]]) | {"encode": math.nan, "density": math.nan, "search": math.nan}
    written = json.loads(json.dumps(without_nan({"rows": [mean_row([row, row])]}), allow_nan=False))
    assert written["rows"][0]["encode"] is None and written["rows"][0]["per_round"][0]["search"] is None
    assert written["rows"][0]["decide"] == 3.0
