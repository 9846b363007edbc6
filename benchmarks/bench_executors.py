"""Per-job overhead and throughput of many short jobs: the local pool vs. a local Ray instance.

Not a test: prints a table (and writes JSON with --out).

    .venv/bin/python benchmarks/bench_executors.py [--jobs 20] [--capacity 2] [--out FILE]

How: the Executors are driven directly, not through the HTTP service, by ``capacity`` threads
that do what the job manager's slots do minus the DuckDB writes: submit a job, take its events
(answering go on after each episode) until it finishes. Each job is ``baseline``, 1 episode x 2
decision steps, a different seed each. Every executor runs two rounds of ``--jobs`` jobs: the
first ("cold") includes its worker processes' first job (imports, the first PyBullet world),
the second ("warm") does not.

Figures: start-up = ``executor.start()`` until it can take jobs (local pool: spawning the
processes, which import lazily; Ray: ``ray.init(num_cpus=capacity)`` of a new local instance);
RSS = this process plus all its descendants (the pool's processes; Ray's GCS, raylet, agents
and worker processes), after start-up and after the runs; per job: latency from submit to
``Finished``, "compute" = the episode's own time as run_job measured it, overhead = latency -
compute; throughput = jobs / wall time of the round. An "in-process" row runs the same jobs
with ``run_job`` directly, one after another, as the floor.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # the local Ray instance on 127.0.0.1 only
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

from engine.config import ExperimentConfig  # noqa: E402
from engine.runner import JobSpec, run_job  # noqa: E402
from workers.executors import Episode, Executor, Failed, Finished, LocalPoolExecutor  # noqa: E402


def tree_rss_mib() -> float:
    me = psutil.Process()
    total = 0
    for p in [me, *me.children(recursive=True)]:
        try:
            total += p.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


def specs(n: int, offset: int) -> list[JobSpec]:
    return [
        JobSpec(
            f"bench-{offset + i}", "baseline", ExperimentConfig(episodes=1, steps_per_episode=2, seed=offset + i + 1)
        )
        for i in range(n)
    ]


def run_round(executor: Executor, jobs: list[JobSpec], capacity: int) -> dict:
    todo: queue.Queue[JobSpec] = queue.Queue()
    for s in jobs:
        todo.put(s)
    latencies, computes, errors = [], [], []
    lock = threading.Lock()

    def slot() -> None:
        while True:
            try:
                spec = todo.get_nowait()
            except queue.Empty:
                return
            t0 = time.perf_counter()
            handle = executor.submit(spec, None)
            compute = 0.0
            while True:
                event = handle.next_event(0.05)
                if event is None:
                    continue
                if isinstance(event, Episode):
                    compute += event.result.timings["total"]
                    handle.reply(True)
                elif isinstance(event, Finished):
                    break
                elif isinstance(event, Failed):
                    with lock:
                        errors.append(event.error)
                    break
            with lock:
                latencies.append(time.perf_counter() - t0)
                computes.append(compute)

    start = time.perf_counter()
    threads = [threading.Thread(target=slot) for _ in range(capacity)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    if errors:
        raise RuntimeError(f"{len(errors)} jobs failed: {errors[0]}")
    overheads = [lat - c for lat, c in zip(latencies, computes, strict=False)]
    return {
        "jobs": len(jobs),
        "wall_s": wall,
        "jobs_per_s": len(jobs) / wall,
        "latency_median_ms": 1e3 * statistics.median(latencies),
        "latency_max_ms": 1e3 * max(latencies),
        "compute_median_ms": 1e3 * statistics.median(computes),
        "overhead_median_ms": 1e3 * statistics.median(overheads),
        "overhead_max_ms": 1e3 * max(overheads),
    }


def bench_executor(name: str, make, n: int, capacity: int) -> dict:
    rss_before = tree_rss_mib()
    t0 = time.perf_counter()
    executor = make()
    executor.start()
    startup = time.perf_counter() - t0
    rss_started = tree_rss_mib()
    cold = run_round(executor, specs(n, 0), capacity)
    warm = run_round(executor, specs(n, n), capacity)
    rss_after = tree_rss_mib()
    t0 = time.perf_counter()
    executor.shutdown()
    return {
        "executor": name,
        "startup_s": startup,
        "shutdown_s": time.perf_counter() - t0,
        "rss_before_mib": rss_before,
        "rss_started_mib": rss_started,
        "rss_after_mib": rss_after,
        "cold": cold,
        "warm": warm,
    }


def bench_in_process(n: int) -> dict:
    latencies, computes = [], []
    for spec in specs(n, 2 * n):
        t0 = time.perf_counter()
        results = list(run_job(spec))
        latencies.append(time.perf_counter() - t0)
        computes.append(sum(r.timings["total"] for r in results))
    wall = sum(latencies)
    return {
        "jobs": n,
        "wall_s": wall,
        "jobs_per_s": n / wall,
        "latency_median_ms": 1e3 * statistics.median(latencies),
        "compute_median_ms": 1e3 * statistics.median(computes),
        "overhead_median_ms": 1e3 * statistics.median(lat - c for lat, c in zip(latencies, computes, strict=False)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=20)
    parser.add_argument("--capacity", type=int, default=2)
    parser.add_argument("--out", help="write the figures as JSON here")
    args = parser.parse_args()

    results = {"in_process": bench_in_process(args.jobs)}
    results["local"] = bench_executor("local pool", lambda: LocalPoolExecutor(args.capacity), args.jobs, args.capacity)

    from workers.ray_executor import RayExecutor  # imports ray only now

    results["ray"] = bench_executor(
        "ray (local instance)", lambda: RayExecutor(None, args.capacity), args.jobs, args.capacity
    )

    ip = results["in_process"]
    print(
        f"{args.jobs} jobs per round, baseline 1 episode x 2 steps, capacity {args.capacity}, "
        f"{psutil.cpu_count()} CPUs; Executors driven directly (no HTTP, no DuckDB)\n"
    )
    print(
        f"in-process run_job, sequential: {ip['jobs_per_s']:.1f} jobs/s, median job {ip['latency_median_ms']:.1f} ms "
        f"(compute {ip['compute_median_ms']:.1f} ms, setup {ip['overhead_median_ms']:.1f} ms)\n"
    )
    header = (
        f"{'executor':22} {'round':5} {'jobs/s':>7} {'wall s':>7} {'lat med ms':>10} {'lat max ms':>10} "
        f"{'compute ms':>10} {'ovh med ms':>10} {'ovh max ms':>10}"
    )
    print(header)
    print("-" * len(header))
    for key in ("local", "ray"):
        r = results[key]
        for rnd in ("cold", "warm"):
            x = r[rnd]
            print(
                f"{r['executor']:22} {rnd:5} {x['jobs_per_s']:7.1f} {x['wall_s']:7.2f} {x['latency_median_ms']:10.1f} "
                f"{x['latency_max_ms']:10.1f} {x['compute_median_ms']:10.1f} {x['overhead_median_ms']:10.1f} "
                f"{x['overhead_max_ms']:10.1f}"
            )
    print()
    for key in ("local", "ray"):
        r = results[key]
        print(
            f"{r['executor']:22} start-up {r['startup_s']:5.2f} s, shutdown {r['shutdown_s']:5.2f} s; RSS of this "
            f"process tree: {r['rss_before_mib']:.0f} MiB before, {r['rss_started_mib']:.0f} MiB started, "
            f"{r['rss_after_mib']:.0f} MiB after the runs"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
