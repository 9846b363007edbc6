"""The single writer's ceiling: how many episodes per second one service stores.

Synthetic workers (no physics) claim runs through the standalone worker's protocol
(workers/protocol.py) and post episodes of the thesis' shape (200 pairs, 4,000 control steps)
over loopback as fast as the service answers. For each count of concurrent writers it prints the
episodes stored per second, the megabytes of request bodies per second, the service's CPU
(seconds of CPU per second of wall time, and per stored episode) and peak RSS. Every count gets
a fresh service and data directory, so the peak RSS is that count's; the clock starts once every
writer has claimed its run.

    .venv/bin/python benchmarks/bench_writer.py --writers 1,4,16,64 --seconds 20

The writers run as threads spread over a few processes; their own CPU (encoding the Arrow
tables, base64, JSON) is printed too, since on a small machine it competes with the service.
Each measured run starts at its first episode; ``--coverage-at 1,100,199`` times, in this
process, what an episode's event numbers cost further into a run (see ``coverage_cost``).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_protocol import cpu_seconds, peak_rss_mib, start_service, stop_service, wait_until_up  # noqa: E402
from engine.config import N_JOINTS, ExperimentConfig  # noqa: E402
from engine.records import EE, A, EpisodeResult, Q, control_table, pairs_table  # noqa: E402
from evaluation.progress import Coverage, episode_progress, episode_summary  # noqa: E402
from storage.catalog import Catalog, new_id  # noqa: E402
from workers.protocol import arrow_to_b64, bytes_to_b64  # noqa: E402

STEPS = 200  # decision steps per episode (the thesis' A.8)
CONTROL_PER_STEP = 20  # control steps per decision step (1 s of 50 ms steps)
EPISODES_PER_RUN = 100_000  # more than any writer posts in a measurement: runs never end mid-way
CHECKPOINT_BYTES = 4096  # a strategy checkpoint of the size a baseline or pca strategy stores
PROCESSES = 4  # writer processes; the writers are threads spread over them


class Writer:
    """One synthetic worker's episodes: fresh pairs each (the coverage the service counts grows as a
    run's would) around a control-step block drawn once (the service only stores it)."""

    def __init__(self, run_id: str, attempt: int, seed: int) -> None:
        self.run_id, self.attempt = run_id, attempt
        self.rng = np.random.default_rng(seed)
        self.block = self.rng.standard_normal((STEPS, CONTROL_PER_STEP, N_JOINTS))
        self.checkpoint = bytes_to_b64(bytes(CHECKPOINT_BYTES))

    def tables(self, episode: int) -> tuple[pa.Table, pa.Table]:
        """The episode's pairs and control steps."""
        rng = self.rng
        pairs = pairs_table(
            self.run_id,
            episode,
            rng.standard_normal((STEPS, 2 * N_JOINTS)),
            rng.standard_normal((STEPS, N_JOINTS)),
            rng.standard_normal((STEPS, 3)) * 0.3,
            rng.standard_normal(STEPS),
            np.full(STEPS, 50),
            ["maxiter"] * STEPS,
        )
        block = self.block
        return pairs, control_table(self.run_id, episode, episode * STEPS, 0.05, block, block, block)

    def body(self, episode: int) -> bytes:
        """One EpisodeUpload of the thesis' shape, as the JSON bytes a worker posts (written out: base64
        needs no escaping, and json.dumps would scan each of its characters for some)."""
        pairs, control = self.tables(episode)
        fields = {
            "attempt": str(self.attempt),
            "episode": str(episode),
            "pairs": f'"{arrow_to_b64(pairs)}"',
            "control_steps": f'"{arrow_to_b64(control)}"',
            "checkpoint": f'"{self.checkpoint}"',
            "timings": '{"episode_s": 1.0}',
            "train_losses": "[]",
        }
        return ("{" + ", ".join(f'"{name}": {value}' for name, value in fields.items()) + "}").encode()


def _writer(url: str, writer: Writer, episode: int, go: Any, stop_at: Any, counts: list, lock: Any) -> None:
    go.wait()
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=300.0) as client:  # a connection opened now: none idles till go
        while time.monotonic() < stop_at.value:
            body = writer.body(episode)
            answer = client.post(f"/worker/runs/{writer.run_id}/episodes", content=body, headers=headers)
            if answer.status_code != 200:
                raise SystemExit(f"episode {episode} of {writer.run_id}: {answer.status_code}: {answer.text[:500]}")
            with lock:
                counts[0] += 1
                counts[1] += len(body)
            episode += 1


def _writer_process(url: str, names: list[str], ready: Any, go: Any, stop_at: Any, out: Any) -> None:
    """Claim a run per name, say so, then post episodes from a thread each between ``go`` and ``stop_at``."""
    counts, lock = [0, 0], threading.Lock()
    threads = []
    with httpx.Client(base_url=url, timeout=300.0) as client:
        for name in names:
            claim = client.post("/worker/claim", json={"worker": name})
            if claim.status_code != 200:
                raise SystemExit(f"{name}: claim answered {claim.status_code}: {claim.text}")
            job = claim.json()
            writer = Writer(job["run_id"], job["attempt"], zlib.crc32(name.encode()))
            args = (url, writer, job["next_episode"], go, stop_at, counts, lock)
            threads.append(threading.Thread(target=_writer, args=args))
    for t in threads:
        t.start()
    ready.release()
    go.wait()
    cpu0 = time.process_time()
    for t in threads:
        t.join()
    out.put((counts[0], counts[1], time.process_time() - cpu0))


def measure(writers: int, seconds: float) -> dict[str, float]:
    """One fresh service (no embedded workers) fed by ``writers`` synthetic writers for ``seconds``,
    timed from when every writer has claimed its run."""
    with tempfile.TemporaryDirectory(prefix="bench-writer-") as tmp:
        os.environ["SANEX_MAX_DECISION_STEPS"] = str(writers * EPISODES_PER_RUN * STEPS)
        proc, port, log = start_service(Path(tmp), workers=0)
        url = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=url, timeout=60.0) as client:
                wait_until_up(client, proc, log)
                body = {
                    "name": f"bench-writer-{writers}",
                    "variants": ["baseline"],
                    "seeds": list(range(writers)),
                    "config": {
                        "episodes": EPISODES_PER_RUN,
                        "steps_per_episode": STEPS,
                        "control_steps_per_decision": CONTROL_PER_STEP,
                    },
                }
                answer = client.post("/experiments", json=body)
                if answer.status_code not in (200, 201):
                    raise SystemExit(f"POST /experiments answered {answer.status_code}: {answer.text}")
            names = [f"writer-{i}" for i in range(writers)]
            groups = [names[i::PROCESSES] for i in range(min(PROCESSES, writers))]
            ctx = mp.get_context("spawn")
            ready, go, stop_at, out = ctx.Semaphore(0), ctx.Event(), ctx.Value("d", 0.0), ctx.Queue()
            procs = [ctx.Process(target=_writer_process, args=(url, g, ready, go, stop_at, out)) for g in groups]
            for p in procs:
                p.start()
            for _ in procs:
                if not ready.acquire(timeout=300):
                    raise SystemExit("the writers did not claim their runs")
            cpu0, t0 = cpu_seconds(proc.pid), time.monotonic()
            stop_at.value = t0 + seconds
            go.set()
            results = [out.get(timeout=seconds + 300) for _ in procs]
            wall = time.monotonic() - t0
            cpu = cpu_seconds(proc.pid) - cpu0
            rss = peak_rss_mib(proc.pid)
            for p in procs:
                p.join()
        finally:
            stop_service(proc)
    episodes = sum(r[0] for r in results)
    return {
        "writers": writers,
        "episodes_per_s": episodes / wall,
        "mb_per_s": sum(r[1] for r in results) / wall / 1e6,
        "service_cpu_per_s": cpu / wall,
        "service_cpu_ms_per_episode": cpu / episodes * 1e3 if episodes else float("nan"),
        "service_peak_rss_mib": rss,
        "writers_cpu_per_s": sum(r[2] for r in results) / wall,
        "episodes": episodes,
    }


def coverage_cost(at: list[int]) -> list[tuple[int, float, float]]:
    """CPU ms of one episode's event numbers with ``e`` episodes of its run stored before it, for each
    ``e`` in ``at``: counted again over every stored pair read back (what the service did before it
    kept each run's coverage) and the kept coverage grown by the episode. The run is stored in a
    DuckDB file as the service stores it."""
    with tempfile.TemporaryDirectory(prefix="bench-writer-") as tmp:
        catalog = Catalog(Path(tmp) / "c.duckdb")
        try:
            config = ExperimentConfig(episodes=max(at) + 1, steps_per_episode=STEPS)
            claim = catalog.create_run(
                new_id("run"),
                "baseline",
                0,
                config.model_dump(mode="json"),
                config.config_hash(),
                config.episodes,
                worker="bench",
                code_version="",
                package_versions={},
            )
            writer = Writer(claim.run.id, claim.attempt, 0)
            coverage = Coverage.of(catalog.pairs_table(claim.run.id))
            costs = []
            for episode in range(config.episodes):
                pairs, control = writer.tables(episode)
                if episode in at:
                    t0 = time.process_time()
                    both = pa.concat_tables([catalog.pairs_table(claim.run.id), pairs])
                    recount = episode_progress(_columns(both, Q), _columns(both, EE), _columns(pairs, A))
                    t1 = time.process_time()
                    grown, _ = episode_summary(coverage, pairs, [])
                    t2 = time.process_time()
                    assert grown == recount, (grown, recount)
                    costs.append((episode, (t1 - t0) * 1e3, (t2 - t1) * 1e3))
                summary, coverage = episode_summary(coverage, pairs, [])
                result = EpisodeResult(episode, pairs, control, bytes(CHECKPOINT_BYTES), [], {})
                catalog.store_episode(claim.run.id, claim.attempt, result, summary=summary)
        finally:
            catalog.close()
    return costs


def _columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(n).to_numpy() for n in names])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--writers", default="1,4,16,64", help="comma-separated counts of concurrent writers (or none)")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured wall time per count")
    parser.add_argument(
        "--coverage-at",
        default="",
        help="comma-separated counts of stored episodes at which to time an episode's coverage "
        "counted again over every stored pair against kept (no service: one run in a DuckDB file)",
    )
    args = parser.parse_args(argv)
    counts = [int(x) for x in args.writers.split(",") if x.strip()]
    if counts:
        print(
            f"{'writers':>7} {'episodes/s':>10} {'MB/s':>7} {'service CPU/s':>13} {'CPU ms/episode':>14} "
            f"{'peak RSS MiB':>12} {'writers CPU/s':>13}"
        )
    for writers in counts:
        r = measure(writers, args.seconds)
        print(
            f"{r['writers']:>7} {r['episodes_per_s']:>10.1f} {r['mb_per_s']:>7.1f} {r['service_cpu_per_s']:>13.2f} "
            f"{r['service_cpu_ms_per_episode']:>14.1f} {r['service_peak_rss_mib']:>12.0f} "
            f"{r['writers_cpu_per_s']:>13.2f}",
            flush=True,
        )
    if args.coverage_at:
        print(f"{'stored episodes':>15} {'recount ms':>10} {'kept ms':>8}")
        for episode, recount, kept in coverage_cost([int(x) for x in args.coverage_at.split(",")]):
            print(f"{episode:>15} {recount:>10.1f} {kept:>8.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
