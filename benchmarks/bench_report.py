"""Wall time of an experiment's evaluation from cold: through the evaluation jobs of a real
service, or (``--synchronous``) in one process as the first report computed it before them.

Not a test: prints figures and writes JSON (default benchmarks/results/bench_report.json).

    .venv/bin/python benchmarks/bench_report.py --data-dir DIR [--experiment ID] [--workers N]
                                                [--publish OUT | --tail | --synchronous [--profile] | --kernels]

It copies DIR's DuckDB file (a stored experiment, e.g. of `sanex submit --preset thesis`) to a
temporary directory and drops the copy's stored metrics, reports, figures and evaluation jobs of
the experiment (``Catalog.forget_results``). By default it then starts a real `sanex serve
--workers N` (default 2) on the copy: at start-up the service queues the evaluation of every
experiment whose runs have ended, and its workers compute it as jobs. Timed: from the first
evaluation job's start to the report being stored (the experiment stage's end, both from the
copy's evaluation attempts), and from the service's launch; per stage, its jobs, their worker
seconds and the longest; then the HTML and the JSON, from the store. CPU is the service's and its
worker processes' user + system time since the launch. ``--publish DIR`` then writes the report
(JSON, Markdown, HTML) and its figures into DIR with `sanex report`, from the store.
``--tail`` replays the wait after the last run: it drops only the figures and the report at
first (the service completes the stored evaluation, e.g. the stages a newer version adds, and
then computes them again), then drops the jobs that only the last run's end makes ready (that
run's run stage at the last checkpoint, its seed's stage and the shared stage there, the figures
and the experiment stage) with what they stored, starts the service again, and times those jobs
alone, on slots that nothing else needs (q = 0 of docs/performance.md, "The wait after the last
run").
``--synchronous`` instead times, in this process, what the first report's request computed
before evaluation jobs (the reference of docs/performance.md, "The first report"): loading every
run, then ``evaluate_experiment`` with nothing known and every figure in both formats;
``--profile`` runs that under cProfile and prints where the time goes. ``--kernels`` times the
report's two O(n^2) measures on the pairs of the experiment's first run at each quarter of its
episodes, against the reference computation of each (the whole kernel matrix through BLAS and
numpy's exp, as ``mean_kde_density`` did; scipy's KD-tree): Eq. 5.2 on the pairs' 5-D PCA
codes, the k-NN entropy on the pairs.
"""

from __future__ import annotations

import argparse
import cProfile
import datetime as dt
import json
import os
import platform
import pstats
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_protocol import (  # noqa: E402
    RESULTS,
    SANEX,
    cpu_seconds,
    evaluation_stages,
    peak_rss_mib,
    start_service,
    stop_service,
    wait_until_up,
)
from service.api.settings import Settings  # noqa: E402
from service.jobs.evaluations import COVERAGE, EXPERIMENT, FIGURES, RUN, SEED, SHARED, metric_key, spec_stage  # noqa: E402
from service.jobs.stored_evaluation import checkpoint_key  # noqa: E402
from storage.catalog import Catalog  # noqa: E402

FROM_THE_STORE = (("html with its figures", "html"), ("json", "json"))  # once the report is stored


def newest_experiment(catalog: Catalog) -> str:
    experiments = catalog.list_experiments(limit=1)
    if not experiments:
        raise SystemExit("no experiment in that data directory")
    return experiments[0].id


def synchronous(db: Path, experiment_id: str, profile: bool) -> dict:
    """The whole evaluation in this process, nothing known: every run loaded (with its commanded
    velocities, for the smoothness), the report and every figure in both formats."""
    from evaluation.data import first_runs
    from evaluation.figure_data import window_run
    from evaluation.report import Known
    from service.jobs import evaluations
    from service.jobs.evaluation_tasks import ExperimentTask
    from service.jobs.stored_evaluation import load_run, sweep_spec

    start = time.perf_counter()
    catalog = Catalog(db, read_only=True)
    try:
        target = evaluations.target(catalog, experiment_id)
        runs = [load_run(catalog, r) for r in target.runs]
        tables = [r for r, p in zip(runs, target.planned, strict=True) if p.in_tables]
        shown = window_run(first_runs(tables))
        window = None if shown is None else catalog.control_steps_table(shown.run_id, episode_from=0, episode_to=0)
    finally:
        catalog.close()
    loaded = time.perf_counter()
    task = ExperimentTask(runs, target.checkpoints, sweep_spec(target.experiment.spec, target.runs), Known(), window)
    profiler = cProfile.Profile() if profile else None
    result = task() if profiler is None else profiler.runcall(task)
    done = time.perf_counter()
    print(f"  loading {len(runs)} runs: {loaded - start:.1f} s")
    print(
        f"  evaluate_experiment and every figure in both formats ({len(result.figures)} files): {done - loaded:.1f} s"
    )
    print(f"  the evaluation in this process: {done - start:.1f} s", flush=True)
    if profiler is not None:
        stats = pstats.Stats(profiler)
        stats.sort_stats("cumulative").print_stats(r"/(engine|evaluation|service)/", 30)  # ours, by total
        stats.sort_stats("tottime").print_stats(15)  # anyone's own time (a thread's kernel: its lock's wait)
    return {
        "load_s": loaded - start,
        "evaluate_s": done - loaded,
        "total_s": done - start,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # KiB on Linux
    }


def kernels(db: Path, experiment_id: str) -> None:
    import numpy as np
    from scipy.spatial import cKDTree

    from engine.density import gaussian_kde_log_density
    from engine.records import pairs_from_table
    from evaluation.metrics import KNN_K, kth_neighbour_distances, mean_kde_density

    catalog = Catalog(db)
    try:
        run = catalog.list_runs(experiment_id)[0]
        pairs = pairs_from_table(catalog.pairs_table(run.id))
    finally:
        catalog.close()
    print(f"run {run.id} ({run.variant}, seed {run.seed}): {len(pairs):,} pairs")
    print(
        f"{'pairs':>7} {'Eq. 5.2 ref (s)':>16} {'this (s)':>9} {'ratio':>6} {'rel. diff':>9}"
        f" {'k-NN ref (s)':>13} {'this (s)':>9} {'ratio':>6} {'max diff':>9}"
    )
    for n in [len(pairs) * q // 4 for q in (1, 2, 3, 4)]:
        x = pairs[:n] - pairs[:n].mean(axis=0)
        codes = x @ np.linalg.svd(x, full_matrices=False)[2][:5].T
        start = time.perf_counter()
        reference = float(
            np.mean(
                np.exp(
                    np.concatenate([gaussian_kde_log_density(codes[i : i + 200], codes, 0.5) for i in range(0, n, 200)])
                )
            )
        )
        density_ref = time.perf_counter() - start
        start = time.perf_counter()
        value = mean_kde_density(codes, 0.5)
        density = time.perf_counter() - start
        z = np.unique(x / x.std(axis=0), axis=0)
        start = time.perf_counter()
        expected = cKDTree(z).query(z, k=KNN_K + 1, workers=-1)[0][:, KNN_K]
        knn_ref = time.perf_counter() - start
        start = time.perf_counter()
        got = kth_neighbour_distances(z, KNN_K)
        knn = time.perf_counter() - start
        print(
            f"{n:>7} {density_ref:>16.2f} {density:>9.2f} {density_ref / density:>6.1f} {value / reference - 1:>9.1e}"
            f" {knn_ref:>13.2f} {knn:>9.2f} {knn_ref / knn:>6.1f} {np.max(np.abs(got - expected)):>9.1e}",
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data-dir", type=Path, required=True, help="the directory of a stored DuckDB file")
    parser.add_argument("--experiment", help="the experiment's id (default: the newest)")
    parser.add_argument("--workers", type=int, default=2, help="the service's worker processes (default 2)")
    parser.add_argument(
        "--synchronous", action="store_true", help="time the whole evaluation in this process instead (no service)"
    )
    parser.add_argument("--profile", action="store_true", help="with --synchronous: under cProfile")
    parser.add_argument("--kernels", action="store_true", help="time Eq. 5.2 and the k-NN entropy against references")
    parser.add_argument(
        "--tail", action="store_true", help="then replay the jobs the last run's end makes ready, and time them"
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_report.json")
    parser.add_argument(
        "--publish", type=Path, metavar="DIR", help="then write the report (json, md, html) and its figures into DIR"
    )
    args = parser.parse_args(argv)
    source = Settings(data_dir=args.data_dir).database
    if not source.is_file():
        parser.error(f"--data-dir: no {source.name} in {args.data_dir}")
    if args.workers < 1:
        parser.error("--workers: at least 1 (the evaluation jobs run on the service's workers)")
    if args.profile and not args.synchronous:
        parser.error("--profile: profiles the --synchronous evaluation")

    copy_dir = Path(tempfile.mkdtemp(prefix="sanex-report-"))
    try:
        db = Settings(data_dir=copy_dir).database
        shutil.copy2(source, db)
        catalog = Catalog(db)
        experiment_id = args.experiment or newest_experiment(catalog)
        if catalog.get_experiment(experiment_id) is None:
            parser.error(f"--experiment: no experiment {experiment_id!r}")
        if args.tail:
            forget_whole(catalog, experiment_id)
        else:
            catalog.forget_results(experiment_id)
        runs = catalog.list_runs(experiment_id)
        pairs = sum(catalog.count_pairs(r.id) for r in runs)
        catalog.close()
        kept = "kept" if args.tail else "dropped"
        print(f"{experiment_id}: {len(runs)} runs, {pairs:,} pairs; its stored results and evaluation jobs {kept}")
        started_at = dt.datetime.now(dt.UTC).isoformat()
        if args.kernels:
            kernels(db, experiment_id)
            return 0
        if args.synchronous:
            timings = {"mode": "synchronous", **synchronous(db, experiment_id, args.profile)}
        else:
            timings = {"mode": "jobs", "workers": args.workers, **through_jobs(copy_dir, experiment_id, args)}
        if args.tail:
            forgotten = forget_tail(db, experiment_id)
            print(f"\nthe last run's tail dropped ({len(forgotten)} jobs), its evaluation again:")
            since = dt.datetime.now(dt.UTC)
            timings["tail"] = {"jobs": forgotten, **through_jobs(copy_dir, experiment_id, args, since=since)}
    finally:
        shutil.rmtree(copy_dir, ignore_errors=True)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    machine = {"cpus": os.cpu_count(), "platform": platform.platform()}
    summary = {"experiment": experiment_id, "runs": len(runs), "pairs": pairs, "started_at": started_at}
    args.out.write_text(json.dumps({**summary, "machine": machine, **timings}, indent=2))
    print(f"wrote {args.out}")
    return 0


def publish(url: str, experiment_id: str, out: Path) -> None:
    """The report as `sanex report` writes it, in three formats, and every figure: from the store."""
    out.mkdir(parents=True, exist_ok=True)
    for fmt, more in (("json", []), ("md", ["--figures", str(out / "figures")]), ("html", [])):
        command = [SANEX, "report", experiment_id, "--format", fmt, "-o", str(out / f"report.{fmt}"), *more]
        subprocess.run([*command, "--url", url], check=True)


def first_job_started(db: Path, experiment_id: str, since: dt.datetime | None = None) -> dt.datetime:
    catalog = Catalog(db, read_only=True)
    try:
        jobs = catalog.evaluation_jobs(experiment_id)
        started = [a["started_at"] for job in jobs for a in catalog.evaluation_attempts(job.id)]
        return min(t for t in started if since is None or t >= since)
    finally:
        catalog.close()


def forget_whole(catalog: Catalog, experiment_id: str) -> None:
    """Drop the stages of every run (the figures, the report) and what they stored, keeping every
    measure: the report waits for every other stage again, so the stages a newer version adds
    are computed before it (a report an older version stored would count as the evaluation done)."""
    whole = [job.id for job in catalog.evaluation_jobs(experiment_id) if job.stage in (FIGURES, EXPERIMENT)]
    catalog.forget_evaluation_jobs(experiment_id, whole, [])


def forget_tail(db: Path, experiment_id: str) -> list[str]:
    """Drop the evaluation jobs that wait for the last run to end, and what they stored: that
    run's run stage at the last checkpoint, its seed's stage and the shared stage there, the
    figures and the experiment stage. The ids dropped."""
    catalog = Catalog(db)
    try:
        last = max(catalog.list_runs(experiment_id), key=lambda r: r.finished_at)
        jobs = catalog.evaluation_jobs(experiment_id)
        c = max(job.spec["checkpoint"] for job in jobs if job.stage == RUN)

        def waits_for_the_last_run(job) -> bool:
            spec = job.spec
            if job.stage in (FIGURES, EXPERIMENT):
                return True
            if spec["checkpoint"] != c:
                return False
            return (
                (job.stage == RUN and spec["run_id"] == last.id)
                or (job.stage == SEED and spec["seed"] == last.seed)
                or job.stage == SHARED
            )

        tail = [job for job in jobs if waits_for_the_last_run(job)]
        metrics = []
        for job in tail:
            if job.stage in (FIGURES, EXPERIMENT):
                continue
            stage = spec_stage(job.spec)
            metrics += [(k[0], k[1], *metric_key(k, job.spec.get("fit"))) for k in stage.entries]
            metrics += [(r, cc, COVERAGE, checkpoint_key(cc)) for r, cc in stage.coverage]
        catalog.forget_evaluation_jobs(experiment_id, [job.id for job in tail], metrics)
        return [job.id for job in tail]
    finally:
        catalog.close()


def through_jobs(
    data_dir: Path, experiment_id: str, args: argparse.Namespace, since: dt.datetime | None = None
) -> dict:
    """The evaluation the service queues at start-up, computed by its workers: until its report
    is stored, then the report from the store. ``since``: timed from the first job started then."""
    launched = time.monotonic()
    proc, port, log = start_service(data_dir, args.workers)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=None) as client:
            wait_until_up(client, proc, log)
            print(f"  sanex serve --workers {args.workers} up after {time.monotonic() - launched:.1f} s", flush=True)
            shown = None
            while True:
                evaluation = client.get(f"/experiments/{experiment_id}/evaluation").json()
                if evaluation["status"] in ("succeeded", "failed"):
                    break
                line = f"{evaluation['jobs_done']}/{evaluation['jobs_total']} jobs done"
                if line != shown:
                    elapsed = time.monotonic() - launched
                    print(f"  {elapsed:7.1f} s  {line}, {evaluation['jobs_running']} running", flush=True)
                    shown = line
                time.sleep(0.5)
            after_launch = time.monotonic() - launched
            if evaluation["status"] == "failed":
                raise SystemExit(f"the evaluation failed: job {evaluation['failed_job']}: {evaluation['error']}")
            workers = [w["pid"] for w in client.get("/health").json()["workers"] if w["pid"]]
            cpu = {"service": cpu_seconds(proc.pid), **{f"worker pid {pid}": cpu_seconds(pid) for pid in workers}}
            requests = []
            for label, fmt in FROM_THE_STORE:
                start = time.monotonic()
                response = client.get(f"/experiments/{experiment_id}/report", params={"format": fmt})
                if response.status_code != 200:
                    raise SystemExit(f"the stored report answered {response.status_code}: {response.text[:300]}")
                requests.append({"request": label, "wall_s": time.monotonic() - start})
            if args.publish is not None:
                publish(f"http://127.0.0.1:{port}", experiment_id, args.publish)
            service_rss = peak_rss_mib(proc.pid)
    finally:
        stop_service(proc)
    db = Settings(data_dir=data_dir).database
    stages = evaluation_stages(db, experiment_id, since)
    stored_after = (stages.pop("report_stored_at") - first_job_started(db, experiment_id, since)).total_seconds()

    print(f"\n  the report stored {stored_after:.1f} s after the first evaluation job started")
    print(f"  ({after_launch:.1f} s after the service's launch, seen by polling GET .../evaluation)")
    for stage, (count, total, longest, _) in stages.items():
        print(f"  {stage:<10} stage: {count:>4} jobs, {total:7.1f} s of worker time, longest {longest:6.1f} s")
    for request in requests:
        print(f"  then {request['request']} from the store: {request['wall_s']:.2f} s")
    print("  CPU since the launch: " + ", ".join(f"{k} {v:.1f} s" for k, v in cpu.items()))
    print(f"  service peak RSS {service_rss:.0f} MiB; {os.cpu_count()} CPUs")
    return {
        "report_stored_after_first_job_s": stored_after,
        "report_stored_after_launch_s": after_launch,
        "stages": {
            k: {"jobs": count, "worker_s": total, "longest_s": longest}
            for k, (count, total, longest, _) in stages.items()
        },
        "from_the_store": requests,
        "cpu_s": cpu,
        "service_peak_rss_mib": service_rss,
    }


if __name__ == "__main__":
    raise SystemExit(main())
