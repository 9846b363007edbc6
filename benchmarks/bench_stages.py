"""What each stage of an experiment's evaluation costs, in one process, on stored runs: the
per-job costs the wait after the last run is made of (docs/performance.md, "The wait after the
last run").

Not a test: prints a table and writes JSON (default benchmarks/results/bench_stages.json).

    .venv/bin/python benchmarks/bench_stages.py --data-dir DIR [--experiment ID] [--runs N]

It opens DIR's DuckDB file read-only, takes the experiment's first N succeeded runs (default
all; one of each variant and seed) as the tables' runs of one experiment, and computes its
evaluation stage by stage as the workers would (evaluation/stages.py,
service/jobs/evaluation_tasks.py), each stage on only the data it reads: every run stage, the
figures stage (every figure in both formats, from what the run stages computed), every seed and
shared stage, then the experiment stage (the report). Timed: loading the runs as the job
manager does, and each stage's computation (wall and CPU). Run it at two sizes (``--runs``)
to see what grows with the runs.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import platform
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from evaluation.data import first_runs  # noqa: E402
from evaluation.figure_data import window_run  # noqa: E402
from evaluation.report import Known  # noqa: E402
from evaluation.stages import PlannedRun, compute_stage, plan  # noqa: E402
from service.api.settings import Settings  # noqa: E402
from service.jobs.evaluation_tasks import ExperimentTask, FiguresTask  # noqa: E402
from service.jobs.stored_evaluation import default_checkpoints, load_run  # noqa: E402
from storage.catalog import Catalog, RunRecord  # noqa: E402
from storage.states import RunStatus  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


class Clock:
    """Wall and CPU seconds of what runs inside ``with clock.time(label):``, added up per label."""

    def __init__(self) -> None:
        self.totals: dict[str, list[float]] = {}  # label -> [count, wall, cpu, longest wall]

    @contextlib.contextmanager
    def time(self, label: str) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        count, total, total_cpu, longest = self.totals.get(label, [0, 0.0, 0.0, 0.0])
        self.totals[label] = [count + 1, total + wall, total_cpu + cpu, max(longest, wall)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data-dir", type=Path, required=True, help="the directory of a stored DuckDB file")
    parser.add_argument("--experiment", help="the experiment's id (default: the newest)")
    parser.add_argument("--runs", type=int, help="the first N succeeded runs (default every one)")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_stages.json")
    args = parser.parse_args(argv)
    database = Settings(data_dir=args.data_dir).database
    if not database.is_file():
        parser.error(f"--data-dir: no {database.name} in {args.data_dir}")
    if args.runs is not None and args.runs < 2:
        parser.error("--runs: at least 2 (an experiment of one run has no shared stage)")
    catalog = Catalog(database, read_only=True)
    try:
        experiments = catalog.list_experiments()
        experiment_id = args.experiment or max(experiments, key=lambda e: e.created_at).id
        one_each: dict[tuple[str, int], RunRecord] = {}  # a sweep's other grid points are not the tables'
        for r in catalog.list_runs(experiment_id):
            if r.status == RunStatus.SUCCEEDED:
                one_each.setdefault((r.variant, r.seed), r)
        records = list(one_each.values())[: args.runs]
        if len(records) < 2:
            parser.error(f"--experiment: {experiment_id} has fewer than 2 succeeded runs")
        checkpoints = default_checkpoints(min(r.episodes_done for r in records))
        infos = [PlannedRun(r.id, r.variant, r.seed) for r in records]
        the_plan = plan(infos, checkpoints)
        by_id = {r.id: r for r in records}
        clock = Clock()
        print(f"{experiment_id}: {len(records)} runs at checkpoints {checkpoints}", flush=True)

        known = Known(entries={}, coverage={})
        for (run_id, c), stage in the_plan.runs.items():
            with clock.time("load: run stage"):
                run = load_run(catalog, by_id[run_id])
            with clock.time(f"run stage, c = {c}"):
                got = compute_stage(stage, [run])
            known.entries.update(got.entries)
            known.coverage.update(got.coverage)
        lean = {}
        with clock.time("load: every run, no commanded velocities"):
            for r in records:
                lean[r.id] = load_run(catalog, r, commanded=False)
        shown = window_run(first_runs(list(lean.values())))
        window = None if shown is None else catalog.control_steps_table(shown.run_id, episode_from=0, episode_to=0)
        figures = FiguresTask(
            list(lean.values()), checkpoints, None, Known(known.entries, known.coverage, strict=True), window
        )
        with clock.time("figures stage (every figure, both formats)"):
            figures()
        for (seed, c), stage in the_plan.seeds.items():
            with clock.time(f"seed stage, c = {c}"):
                got = compute_stage(
                    stage,
                    [lean[i] for i in the_plan.seed_runs(seed, infos)],
                    Known(known.entries, known.coverage, strict=True),
                )
            known.entries.update(got.entries)
        for c, stage in the_plan.shared.items():
            with clock.time(f"shared stage, c = {c}"):
                got = compute_stage(stage, list(lean.values()), Known(known.entries, known.coverage, strict=True))
            known.entries.update(got.entries)
        task = ExperimentTask(list(lean.values()), checkpoints, None, Known(known.entries, known.coverage, strict=True))
        with clock.time("experiment stage (the report)"):
            task()
    finally:
        catalog.close()

    print("\n| what | jobs | wall s | CPU s | longest s |\n|---|---|---|---|---|")
    for label, (count, wall, cpu, longest) in clock.totals.items():
        print(f"| {label} | {count} | {wall:.1f} | {cpu:.1f} | {longest:.1f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "experiment": experiment_id,
                "runs": len(records),
                "checkpoints": checkpoints,
                "measured_at": dt.datetime.now(dt.UTC).isoformat(),
                "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                "stages": {
                    k: dict(zip(("jobs", "wall_s", "cpu_s", "longest_s"), v, strict=True))
                    for k, v in clock.totals.items()
                },
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
