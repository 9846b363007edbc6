"""A soak test: many clients at once against a real `sanex serve` whose worker processes are
killed at random, and afterwards nothing lost and nothing twice.

20 client threads submit 200 distinct tiny experiments (one run each, cheap variants, seed i
for experiment i) and resubmit some of them from another thread (the same specification: the
existing experiment, never a second); meanwhile a killer SIGKILLs a worker process of the
service that is running a run, every 1-3 s (30 times, or until every run has ended), and a
sampler reads the service's resident memory. Then, through the API only: every run
succeeded, with its attempts as its history records them (one succeeded attempt, the lost
ones before it); every episode is stored once, by one attempt, and every (episode, step) pair
once; the pairs of every run a kill interrupted, and of a few others, are bit for bit those of
the same run computed uninterrupted in this process; and the service's memory stayed under a
bound. Its figures are in docs/design.md (print them with ``-s``).
"""

from __future__ import annotations

import os
import random
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import pyarrow.compute as pc
import pytest

from tests.helpers.pairs import reference_pairs
from tests.helpers.server import served_pairs, wait_for

pytestmark = pytest.mark.slow

CLIENTS = 20
EXPERIMENTS = 200
RESUBMITTED = 40  # experiments submitted a second time, by another client
VARIANTS = ("baseline", "uniform", "max_speed", "pink", "ou")  # the cheap ones: no search, no encoder
CONFIG = {"episodes": 2, "steps_per_episode": 3}
KILL_EVERY_S = (1.0, 3.0)  # between kills: a fresh worker process needs about a second to start
KILLS = 30
RSS_BOUND_MIB = 1536  # generous: the service at rest is a few hundred MiB
UNINTERRUPTED_SAMPLE = 10  # runs no kill touched whose pairs are compared as well


def _spec(i: int) -> dict:
    return {"name": f"soak-{i}", "variants": [VARIANTS[i % len(VARIANTS)]], "seeds": [i], "config": CONFIG}


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def _parent(pid: int) -> int | None:
    """The parent of a live process (Linux: /proc/PID/stat), None once it has gone."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])
    except (FileNotFoundError, ProcessLookupError):
        return None


def test_many_clients_and_killed_workers_lose_nothing_and_duplicate_nothing(serve):
    # Runs only: 200 one-run experiments' evaluations (their figures) would take the slots for minutes.
    server = serve(workers=2, env={"SANEX_MAX_ATTEMPTS": "1000", "SANEX_EVALUATE": "on_request"})
    service_pid = server.proc.pid
    # experiment i is submitted by client i % CLIENTS; the first RESUBMITTED again by the client after it
    plans = {c: [i for i in range(EXPERIMENTS) if i % CLIENTS == c] for c in range(CLIENTS)}
    for i in range(RESUBMITTED):
        plans[(i + 1) % CLIENTS].append(i)
    answers: list[tuple[int, int, str]] = []  # (experiment, status code, id)
    errors: list[BaseException] = []
    start = threading.Barrier(CLIENTS)

    def submit(c: int) -> None:
        try:
            with server.client() as client:
                start.wait()
                for i in plans[c]:
                    response = client.post("/experiments", json=_spec(i))
                    answers.append((i, response.status_code, response.json()["id"]))
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    finished = threading.Event()
    kills: list[int] = []
    rss = [_rss_mib(service_pid)]

    def kill_workers() -> None:
        rng = random.Random(25)
        try:
            with server.client() as client:
                while len(kills) < KILLS and not finished.wait(rng.uniform(*KILL_EVERY_S)):
                    workers = client.get("/health").json()["workers"]
                    busy = [w["pid"] for w in workers if w["alive"] and w["pid"] and w["run_id"]]
                    busy = [pid for pid in busy if _parent(pid) == service_pid]  # the service's own only
                    if busy:
                        pid = rng.choice(busy)
                        try:
                            os.kill(pid, signal.SIGKILL)
                        except ProcessLookupError:
                            continue  # it ended between the look and the kill
                        kills.append(pid)
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    def sample_memory() -> None:
        while not finished.wait(0.2):
            rss.append(_rss_mib(service_pid))

    began = time.monotonic()
    clients = [threading.Thread(target=submit, args=(c,)) for c in range(CLIENTS)]
    helpers = [threading.Thread(target=kill_workers), threading.Thread(target=sample_memory)]
    for t in clients + helpers:
        t.start()
    try:
        for t in clients:
            t.join()
        assert not errors, errors
        with server.client() as client:

            def everything_ended() -> bool:
                response = client.get("/runs", params={"status": "succeeded", "limit": 1})
                return int(response.headers["X-Total-Count"]) == EXPERIMENTS

            wait_for(everything_ended, timeout=600.0, interval=1.0, what="every run to succeed")
    finally:
        finished.set()
        for t in helpers:
            t.join()
    duration = time.monotonic() - began
    assert not errors, errors

    # every specification made one experiment, whoever submitted it and however often
    assert len(answers) == EXPERIMENTS + RESUBMITTED
    by_experiment: dict[int, list[tuple[int, str]]] = {}
    for i, code, exp_id in answers:
        by_experiment.setdefault(i, []).append((code, exp_id))
    assert sorted(by_experiment) == list(range(EXPERIMENTS))
    for i, got in by_experiment.items():
        codes = sorted(code for code, _ in got)
        assert codes == ([200, 201] if i < RESUBMITTED else [201]) and len({e for _, e in got}) == 1, (i, got)

    with server.client() as client:
        response = client.get("/experiments", params={"name": "soak-", "limit": 1000})
        assert int(response.headers["X-Total-Count"]) == EXPERIMENTS
        experiments = {e["id"]: e for e in response.json()}
        assert experiments.keys() == {got[0][1] for got in by_experiment.values()}
        response = client.get("/runs", params={"limit": 1000})
        assert int(response.headers["X-Total-Count"]) == EXPERIMENTS
        runs = response.json()
        assert {r["experiment_id"] for r in runs} == experiments.keys()
        assert Counter(r["status"] for r in runs) == {"succeeded": EXPERIMENTS}

        retried, attempts, lost = [], 0, 0
        episodes, steps = CONFIG["episodes"], CONFIG["steps_per_episode"]
        for run in runs:
            detail = client.get(f"/runs/{run['id']}").json()
            history = detail["attempt_history"]
            outcomes = [a["outcome"] for a in history]
            # the attempts as recorded: one succeeded, last; every one before it lost to a kill
            assert detail["attempts"] == len(history) and [a["attempt"] for a in history] == list(
                range(1, len(history) + 1)
            )
            assert outcomes[-1] == "succeeded" and set(outcomes[:-1]) <= {"lost"}, (run["id"], history)
            assert detail["episodes_done"] == detail["episodes_total"] == episodes
            stored = client.get(f"/runs/{run['id']}/episodes").json()
            assert sorted(e["episode"] for e in stored) == list(range(episodes)), (run["id"], stored)
            assert {e["attempt"] for e in stored} <= {a["attempt"] for a in history}
            pairs = served_pairs(client, run["id"])
            keys = Counter(zip(pairs["episode"].to_pylist(), pairs["step"].to_pylist(), strict=True))
            assert keys == {(e, s): 1 for e in range(episodes) for s in range(steps)}, run["id"]
            attempts += len(history)
            lost += outcomes.count("lost")
            if len(history) > 1:
                retried.append((detail, pairs))

        # bit for bit a clean run's: every run a kill interrupted, and a few others
        others = [r for r in runs if r["attempts"] == 1][:UNINTERRUPTED_SAMPLE]
        compared = retried + [(r, served_pairs(client, r["id"])) for r in others]
        for run, pairs in compared:
            expected = reference_pairs(run["variant"], CONFIG, run["seed"])
            assert pairs.equals(expected), run["id"]
            assert pc.max(pairs["episode"]).as_py() == episodes - 1

        health = client.get("/health").json()
        assert len(health["workers"]) == 2 and all(w["alive"] for w in health["workers"])

    peak = max(rss)
    print(
        f"\nsoak: {EXPERIMENTS} experiments ({len(answers)} submissions by {CLIENTS} clients), {len(kills)} workers "
        f"killed, {len(retried)} runs retried ({lost} lost attempts, {attempts} in all), pairs of "
        f"{len(compared)} runs compared; service RSS {rss[0]:.0f} MiB at start, peak {peak:.0f} MiB "
        f"({len(rss)} samples); {duration:.0f} s"
    )
    assert kills and retried, "the killer must have interrupted runs for the test to mean anything"
    assert peak < RSS_BOUND_MIB
