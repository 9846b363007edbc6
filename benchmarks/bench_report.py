"""Wall time of an experiment's first report, nothing cached, through the service.

Not a test: prints figures and writes JSON (default benchmarks/results/bench_report.json).

    .venv/bin/python benchmarks/bench_report.py --data-dir DIR [--experiment ID] [--publish OUT]
                                                [--profile | --kernels]

It copies DIR's DuckDB file (a stored experiment, e.g. of `sanex submit --preset thesis`) to
a temporary directory, drops the copy's stored metrics and reports of the experiment
(``Catalog.forget_results``) and starts a real `sanex serve --workers 1` on it. Then, timed one
after the other: the report as JSON (every metric computed from the pairs), as HTML (its
figures rendered as well), and the JSON again (from the cache). CPU is the service process's
user + system time over each request. ``--profile`` instead computes the JSON report in this
process under cProfile and prints where the time goes. ``--publish DIR`` then writes the report
(JSON, Markdown, HTML) and its figures into DIR with `sanex report`, from the cache.
``--kernels`` times the report's two O(n^2) measures on the pairs of the experiment's first run
at each quarter of its episodes, against the reference computation of each (the whole kernel
matrix through BLAS and numpy's exp, as ``mean_kde_density`` did; scipy's KD-tree): Eq. 5.2 on
the pairs' 5-D PCA codes, the k-NN entropy on the pairs.
"""

from __future__ import annotations

import argparse
import cProfile
import datetime as dt
import json
import os
import platform
import pstats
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
    peak_rss_mib,
    start_service,
    stop_service,
    wait_until_up,
)
from service.api.settings import Settings  # noqa: E402
from storage.catalog import Catalog  # noqa: E402

REQUESTS = (("json, nothing cached", "json"), ("html with its figures", "html"), ("json again, cached", "json"))


def newest_experiment(catalog: Catalog) -> str:
    experiments = catalog.list_experiments(limit=1)
    if not experiments:
        raise SystemExit("no experiment in that data directory")
    return experiments[0].id


def profile(db: Path, experiment_id: str) -> None:
    from service.jobs.stored_evaluation import report_cached

    catalog = Catalog(db)
    try:
        profiler = cProfile.Profile()
        start = time.perf_counter()
        profiler.runcall(report_cached, catalog, experiment_id, None)
        print(f"report of {experiment_id} in this process: {time.perf_counter() - start:.1f} s")
        stats = pstats.Stats(profiler)
        stats.sort_stats("cumulative").print_stats(r"/(engine|evaluation|service)/", 30)  # ours, by total
        stats.sort_stats("tottime").print_stats(15)  # anyone's own time (a thread's kernel: its lock's wait)
    finally:
        catalog.close()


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
    parser.add_argument("--profile", action="store_true", help="profile the JSON report in this process instead")
    parser.add_argument("--kernels", action="store_true", help="time Eq. 5.2 and the k-NN entropy against references")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_report.json")
    parser.add_argument(
        "--publish", type=Path, metavar="DIR", help="then write the report (json, md, html) and its figures into DIR"
    )
    args = parser.parse_args(argv)
    source = Settings(data_dir=args.data_dir).database
    if not source.is_file():
        parser.error(f"--data-dir: no {source.name} in {args.data_dir}")

    copy_dir = Path(tempfile.mkdtemp(prefix="sanex-report-"))
    try:
        db = Settings(data_dir=copy_dir).database
        shutil.copy2(source, db)
        catalog = Catalog(db)
        experiment_id = args.experiment or newest_experiment(catalog)
        if catalog.get_experiment(experiment_id) is None:
            parser.error(f"--experiment: no experiment {experiment_id!r}")
        catalog.forget_results(experiment_id)
        runs = catalog.list_runs(experiment_id)
        pairs = sum(catalog.count_pairs(r.id) for r in runs)
        catalog.close()
        print(f"{experiment_id}: {len(runs)} runs, {pairs:,} pairs; its stored metrics and reports dropped", flush=True)
        if args.profile or args.kernels:
            (profile if args.profile else kernels)(db, experiment_id)
            return 0
        timings = serve_and_time(copy_dir, experiment_id, args.publish)
    finally:
        shutil.rmtree(copy_dir, ignore_errors=True)

    print()
    for label, wall, cpu in timings["requests"]:
        print(f"  {label:<24} {wall:7.1f} s wall  {cpu:7.1f} s service CPU")
    print(f"  service peak RSS {timings['service_peak_rss_mib']:.0f} MiB; {os.cpu_count()} CPUs")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "experiment": experiment_id,
                "runs": len(runs),
                "pairs": pairs,
                "started_at": timings["started_at"],
                "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                "requests": [{"request": r[0], "wall_s": r[1], "service_cpu_s": r[2]} for r in timings["requests"]],
                "service_peak_rss_mib": timings["service_peak_rss_mib"],
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0


def publish(url: str, experiment_id: str, out: Path) -> None:
    """The report as `sanex report` writes it, in three formats, and every figure: from the cache."""
    out.mkdir(parents=True, exist_ok=True)
    for fmt, more in (("json", []), ("md", ["--figures", str(out / "figures")]), ("html", [])):
        command = [SANEX, "report", experiment_id, "--format", fmt, "-o", str(out / f"report.{fmt}"), *more]
        subprocess.run([*command, "--url", url], check=True)


def serve_and_time(data_dir: Path, experiment_id: str, publish_to: Path | None) -> dict:
    proc, port, log = start_service(data_dir, 1)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=None) as client:
            wait_until_up(client, proc, log)
            started_at = dt.datetime.now(dt.UTC).isoformat()
            requests = []
            for label, fmt in REQUESTS:
                cpu, start = cpu_seconds(proc.pid), time.monotonic()
                response = client.get(f"/experiments/{experiment_id}/report", params={"format": fmt})
                response.raise_for_status()
                requests.append((label, time.monotonic() - start, cpu_seconds(proc.pid) - cpu))
                print(f"  {label}: {requests[-1][1]:.1f} s", flush=True)
            if publish_to is not None:
                publish(f"http://127.0.0.1:{port}", experiment_id, publish_to)
            return {"started_at": started_at, "requests": requests, "service_peak_rss_mib": peak_rss_mib(proc.pid)}
    finally:
        stop_service(proc)


if __name__ == "__main__":
    raise SystemExit(main())
