"""Wall time of a whole protocol through the service: `sanex serve` with embedded workers, one experiment.

Not a test: prints progress and figures and writes JSON (default benchmarks/results/bench_protocol.json).

    .venv/bin/python benchmarks/bench_protocol.py [--preset thesis] [--search lean] [--workers 2]

It starts a real `sanex serve --workers N` on a loopback port with a fresh DuckDB file, submits
the preset (``--episodes`` / ``--steps`` shrink it for a smoke run), follows it to its end and
stops the service. Wall time runs from the submission to the experiment's last stored episode.
Per run: its duration and worker; per worker process: its peak RSS (``getrusage`` maximum,
reported with every episode, ``peak_rss_mb`` of ``GET /runs/{id}``); the service process's own
peak (VmHWM of /proc, Linux) at the end. Then it waits for the report, which evaluation jobs
compute on the same workers as the runs go, and prints how long after the last run's end it was
stored, and each stage's jobs and worker time (``--seeds 0``: the thesis preset of one seed).
``--stored EXPERIMENT --data-dir DIR`` runs nothing: it prints that wait, job by job, for an
experiment that ran already (the service stopped).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from service.cli.usage import search_choices  # noqa: E402
from service.client.presets import PRESETS  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SANEX = str(Path(sys.executable).with_name("sanex"))
ACTIVE = ("queued", "running")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peak_rss_mib(pid: int) -> float:
    """The peak resident set of a live process (Linux: VmHWM in /proc/PID/status), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmHWM for process {pid}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process so far (Linux: /proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def start_service(data_dir: Path, workers: int) -> tuple[subprocess.Popen, int, Path]:
    """A real `sanex serve --workers N` on a free loopback port over ``data_dir``: the process,
    its port and its log (data_dir/serve.log)."""
    port = free_port()
    log = data_dir / "serve.log"
    command = [SANEX, "serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir)]
    with open(log, "ab") as log_file:
        proc = subprocess.Popen([*command, "--workers", str(workers)], stdout=log_file, stderr=subprocess.STDOUT)
    return proc, port, log


def stop_service(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()


def wait_until_up(client: httpx.Client, proc: subprocess.Popen, log: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"sanex serve exited with {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            if all(w["pid"] for w in client.get("/health").json()["workers"]):
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"sanex serve did not come up within {timeout:.0f} s: {log}")


def evaluation_stages(database: Path, experiment_id: str, since: dt.datetime | None = None) -> dict:
    """Per stage of the evaluation: jobs, worker seconds (their successful attempts), the longest,
    and how many ran after the last run ended; and when the report was stored. ``since``: only
    the jobs that started then or later."""
    from storage.catalog import Catalog

    catalog = Catalog(database)
    try:
        runs = catalog.list_runs(experiment_id)
        last = max(r.finished_at for r in runs if r.finished_at)
        out: dict = {}
        for job in catalog.evaluation_jobs(experiment_id):
            (attempt,) = [a for a in catalog.evaluation_attempts(job.id) if a["outcome"] == "succeeded"]
            if since is not None and attempt["started_at"] < since:
                continue
            seconds = (attempt["finished_at"] - attempt["started_at"]).total_seconds()
            count, total, longest, after = out.get(job.stage, (0, 0.0, 0.0, 0))
            out[job.stage] = (
                count + 1,
                total + seconds,
                max(longest, seconds),
                after + (attempt["finished_at"] > last),
            )
            if job.stage == "experiment":
                out["report_stored_at"] = attempt["finished_at"]
        return out
    finally:
        catalog.close()


def stored_wait(database: Path, experiment_id: str) -> int:
    """``--stored``: the wait after the last run of an experiment that ran already, from its
    DuckDB file (the service stopped): when the report was stored, and every evaluation job that
    ended after the last run, with its start and end from that run's end."""
    from storage.catalog import Catalog

    catalog = Catalog(database, read_only=True)
    try:
        runs = catalog.list_runs(experiment_id)
        if not runs or any(r.finished_at is None for r in runs):
            raise SystemExit(f"--stored: experiment {experiment_id!r} has no runs, or runs that have not ended")
        last = max(runs, key=lambda r: r.finished_at)
        tail = []
        for job in catalog.evaluation_jobs(experiment_id):
            for a in catalog.evaluation_attempts(job.id):
                if a["outcome"] == "succeeded" and a["finished_at"] > last.finished_at:
                    start, end = ((a[k] - last.finished_at).total_seconds() for k in ("started_at", "finished_at"))
                    tail.append((start, end, job.stage, job.id.split("/", 1)[1]))
    finally:
        catalog.close()
    print(f"{experiment_id}: {len(runs)} runs, the last ({last.variant}, seed {last.seed}) ended {last.finished_at}")
    for start, end, stage, what in sorted(tail):
        print(f"  {start:+7.1f} s .. {end:+7.1f} s  {stage:<10} {what}")
    reports = [end for _, end, stage, _ in tail if stage == "experiment"]
    if not reports:
        raise SystemExit("no report was stored after the last run ended")
    print(f"the report stored {max(reports):.1f} s after the last run ended")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="thesis")
    parser.add_argument("--search", choices=search_choices(), default="lean", help="the config's search (default lean)")
    parser.add_argument("--workers", type=int, default=2, help="embedded worker processes (default 2)")
    parser.add_argument("--episodes", type=int, help="override the preset's episodes (a smoke run)")
    parser.add_argument("--steps", type=int, help="override the preset's steps_per_episode (a smoke run)")
    parser.add_argument("--seeds", help="comma-separated seeds instead of the preset's (e.g. 0: one seed of each run)")
    parser.add_argument("--poll", type=float, default=10.0, help="seconds between progress lines (default 10)")
    parser.add_argument(
        "--data-dir", type=Path, help="keep the DuckDB file here (default: a temporary directory, removed)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_protocol.json")
    parser.add_argument(
        "--stored", metavar="EXPERIMENT", help="run nothing: the wait after the last run of EXPERIMENT in --data-dir"
    )
    args = parser.parse_args(argv)
    if args.stored is not None:
        if args.data_dir is None:
            parser.error("--stored needs --data-dir, the service's data directory (the service stopped)")
        return stored_wait(args.data_dir / "sanex.duckdb", args.stored)
    if (
        args.workers < 1
        or args.poll <= 0
        or (args.episodes is not None and args.episodes < 1)
        or (args.steps is not None and args.steps < 1)
    ):
        parser.error("--workers, --episodes and --steps must be >= 1, --poll > 0")

    body = json.loads(json.dumps(PRESETS[args.preset]))
    body["config"] = {**body["config"], "search": args.search}
    if args.episodes:
        body["config"]["episodes"] = args.episodes
    if args.steps:
        body["config"]["steps_per_episode"] = args.steps
    if args.seeds:
        body["seeds"] = [int(s) for s in args.seeds.split(",") if s.strip()]
    body["force"] = True

    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="sanex-protocol-"))
    data_dir.mkdir(parents=True, exist_ok=True)
    proc, port, log = start_service(data_dir, args.workers)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as client:
            wait_until_up(client, proc, log)
            print(
                f"sanex serve --workers {args.workers} up on port {port}; submitting {args.preset} "
                f"({len(body['variants'])} variants x {len(body['seeds'])} seeds, config {body['config']})",
                flush=True,
            )
            health = client.get("/health").json()
            cpu_at_submit = {
                "service": cpu_seconds(proc.pid),
                **{w["pid"]: cpu_seconds(w["pid"]) for w in health["workers"] if w["pid"]},
            }
            started_at = dt.datetime.now(dt.UTC)
            start = time.monotonic()
            response = client.post("/experiments", json=body)
            response.raise_for_status()
            experiment = response.json()
            while True:
                experiment = client.get(f"/experiments/{experiment['id']}").json()
                elapsed = time.monotonic() - start
                running = sum(r["status"] == "running" for r in experiment["runs"])
                print(
                    f"  {elapsed / 60:6.1f} min"
                    f"  {experiment['episodes_done']:>5}/{experiment['episodes_total']} episodes"
                    f"  {running} running  status {experiment['status']}",
                    flush=True,
                )
                if experiment["status"] not in ACTIVE:
                    break
                time.sleep(args.poll)
            runs = [client.get(f"/runs/{r['id']}").json() for r in experiment["runs"]]
            # The report is computed by evaluation jobs as the runs go: wait until it is stored.
            while (answer := client.get(f"/experiments/{experiment['id']}/report")).status_code == 202:
                time.sleep(0.5)
            answer.raise_for_status()
            service_rss_peak = peak_rss_mib(proc.pid)
            cpu = {"service": cpu_seconds(proc.pid) - cpu_at_submit["service"]}
            for worker in (w for w in health["workers"] if w["pid"]):
                cpu[f"worker pid {worker['pid']}"] = cpu_seconds(worker["pid"]) - cpu_at_submit.get(worker["pid"], 0.0)
        last_finish = max(dt.datetime.fromisoformat(r["finished_at"]) for r in runs if r["finished_at"])
        wall_s = (last_finish - started_at).total_seconds()
        stop_service(proc)
        stages = evaluation_stages(data_dir / "sanex.duckdb", experiment["id"])
    finally:
        if proc.poll() is None:
            stop_service(proc)
        if args.data_dir is None:
            shutil.rmtree(data_dir, ignore_errors=True)

    workers: dict[str, float] = {}
    for r in runs:
        if r["worker"] and r["peak_rss_mb"] is not None:
            workers[r["worker"]] = max(workers.get(r["worker"], 0.0), r["peak_rss_mb"])
    by_variant: dict[str, list[float]] = {}
    for r in runs:
        by_variant.setdefault(r["variant"], []).append(r["duration_s"])

    print()
    print(
        f"{args.preset} preset, search={args.search}, {args.workers} workers on {os.cpu_count()} cores: "
        f"status {experiment['status']}, wall time {wall_s / 60:.1f} min ({wall_s:.0f} s), "
        f"{experiment['episodes_done']} episodes"
    )
    for variant, durations in by_variant.items():
        print(
            f"  {variant:<12} {len(durations)} runs, {min(durations) / 60:.1f}-{max(durations) / 60:.1f} min each "
            f"(sum {sum(durations) / 60:.1f} min)"
        )
    for worker, rss in sorted(workers.items()):
        print(f"  worker {worker}: peak RSS {rss:.0f} MiB")
    report_at = stages.pop("report_stored_at")
    ready_s = (report_at - last_finish).total_seconds()
    print(f"  the report stored {ready_s:.1f} s after the last run ended (evaluation jobs on the same workers)")
    for stage, (count, total, longest, after) in stages.items():
        print(
            f"  {stage:<10} stage: {count:>4} jobs, {total:7.1f} s of worker time, longest {longest:6.1f} s, "
            f"{after:>3} ran after the last run ended"
        )
    print(f"  service process: peak RSS {service_rss_peak:.0f} MiB")
    print(
        "  CPU time from submission to the end: "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in cpu.items())
        + f" (of {args.workers} x {wall_s / 60:.1f} min of wall time on the workers)"
    )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "command": " ".join([Path(sys.executable).name, *sys.argv]),
                "date": started_at.isoformat(),
                "machine": {
                    "cpus": os.cpu_count(),
                    "platform": platform.platform(),
                    "python": platform.python_version(),
                },
                "preset": args.preset,
                "body": body,
                "workers": args.workers,
                "status": experiment["status"],
                "wall_s": wall_s,
                "episodes_done": experiment["episodes_done"],
                "runs": [
                    {
                        k: r[k]
                        for k in (
                            "id",
                            "variant",
                            "seed",
                            "status",
                            "worker",
                            "started_at",
                            "finished_at",
                            "duration_s",
                            "peak_rss_mb",
                            "timings",
                        )
                    }
                    for r in runs
                ],
                "worker_peak_rss_mb": workers,
                "service_peak_rss_mb": service_rss_peak,
                "cpu_s": cpu,
                "report_ready_after_last_run_s": ready_s,
                "evaluation_stages": {
                    k: dict(zip(("jobs", "total_s", "longest_s", "after_last_run"), v, strict=True))
                    for k, v in stages.items()
                },
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}")
    return 0 if experiment["status"] == "succeeded" else 1


if __name__ == "__main__":
    raise SystemExit(main())
