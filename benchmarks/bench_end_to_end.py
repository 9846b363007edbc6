"""Whole runs end to end, each in a fresh process: the fast engine against the naive reference.

Not a test: prints a markdown table and writes JSON (default benchmarks/results/bench_end_to_end.json).

    .venv/bin/python benchmarks/bench_end_to_end.py [--episodes 22] [--steps 50] [--search lean] \\
        [--variants pca autoencoder] [--rounds 1] [--out FILE]

One run is the thesis' setting scaled down in length only: the windows are the thesis' (K = 20,
L = 50 episodes: they hold the whole run), popsize 16, 50 iterations. Three ways to run it, each
a fresh interpreter timed from the parent, from its start to its exit, so imports, numba's cache
loads and torch's first calls count as a user waits for them:

- ``sanex run``: the command line a user runs (``--search`` as given), storing into a new
  DuckDB file;
- ``engine``: ``engine.runner.run_job`` alone, its results dropped;
- ``naive``: ``reference.exploration.run_reference``, the thesis' algorithms with its own tools,
  refitted at every decision step (pycma whatever ``--search`` says).

The ``engine`` and ``naive`` children also report their own seconds from their first line to
their last import (``imports``; what a run imports lazily counts in ``run``) and in the run
(``run``), and of the run the seconds of physics, deciding and episode-end fits; the rest of the
wall time is the interpreter's start and exit. The ratio is naive / fast, on wall time; the
ceiling is the ratio the engine would reach had its decisions cost nothing (naive wall /
(engine wall - engine decide)): physics, which both pay, bounds it. Each round runs every
configuration once, one after the other.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
IMPLS = ("sanex run", "engine", "naive")
PARTS = ("physics", "decide", "fit")  # seconds of a run, summed over its episodes


def child(impl: str, variant: str, config_json: str) -> None:
    """One run (``engine`` or ``naive``) in this process; prints its own seconds as JSON."""
    started = time.perf_counter()
    sys.path.insert(0, str(ROOT))
    from engine.config import ExperimentConfig

    config = ExperimentConfig.model_validate_json(config_json)
    if impl == "engine":
        from engine.runner import JobSpec, run_job

        runs = run_job(JobSpec("end-to-end", variant, config))
    else:
        from reference.exploration import run_reference

        runs = run_reference(variant, config)
    imported = time.perf_counter()
    parts, episodes = dict.fromkeys(PARTS, 0.0), 0
    for result in runs:
        episodes += 1
        if impl == "engine":
            spent = {part: result.timings[part] for part in PARTS}
        else:
            spent = {"physics": result.physics_seconds, "decide": result.decide_seconds, "fit": result.fit_seconds}
        for part, seconds in spent.items():
            parts[part] += seconds
    run = time.perf_counter() - imported
    print(json.dumps({"imports": imported - started, "run": run, "episodes": episodes, **parts}))


def timed(command: list[str], tmp: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    load = os.getloadavg()[0]
    start = time.perf_counter()
    out = subprocess.run(command, check=True, capture_output=True, text=True, cwd=tmp, env=env).stdout
    row = {"wall": time.perf_counter() - start, "load_average": [load, os.getloadavg()[0]]}
    report = [line for line in out.splitlines() if line.startswith("{")]
    return {**row, **(json.loads(report[-1]) if report else {})}


def command(impl: str, variant: str, config, tmp: Path, round_: int) -> list[str]:
    if impl == "sanex run":
        sanex = str(Path(sys.executable).with_name("sanex"))
        db = tmp / f"{variant}-{round_}.duckdb"
        return [
            sanex,
            "run",
            "--variant",
            variant,
            "--episodes",
            str(config.episodes),
            "--steps",
            str(config.steps_per_episode),
            "--seed",
            str(config.seed),
            "--search",
            config.search,
            "--db",
            str(db),
            "--quiet",
        ]
    return [sys.executable, __file__, "--child", impl, variant, config.model_dump_json()]


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] == ["--child"]:
        child(*sys.argv[2:5])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=22)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--search", choices=("cma", "lean"), default="lean")
    parser.add_argument("--variants", nargs="+", choices=("pca", "autoencoder"), default=["pca", "autoencoder"])
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_end_to_end.json")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.rounds < 1:
        parser.error("--episodes, --steps and --rounds must be >= 1")
    sys.path.insert(0, str(ROOT))
    from engine.config import ExperimentConfig

    config = ExperimentConfig(episodes=args.episodes, steps_per_episode=args.steps, seed=args.seed, search=args.search)
    measured: dict[tuple[str, str], list[dict]] = {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sanex-e2e-") as tmp:
        for round_ in range(args.rounds):
            for variant in args.variants:
                for impl in IMPLS:
                    print(f"round {round_ + 1}/{args.rounds}: {variant} / {impl} ...", file=sys.stderr, flush=True)
                    row = timed(command(impl, variant, config, Path(tmp), round_), Path(tmp))
                    measured.setdefault((variant, impl), []).append(row)
    print(
        f"{args.episodes} episodes x {args.steps} steps, K = {config.kde_window_episodes}, L = "
        f"{config.pca_window_episodes}, search {args.search} (naive: pycma), seed {args.seed}; wall seconds of a "
        f"fresh process, the mean of {args.rounds} round(s); {os.cpu_count()} cores"
    )
    print()
    print(
        "| variant | implementation | wall (s) | imports (s) | run (s) | physics (s) | decide (s) | fit (s) "
        "| naive / this | ceiling | 1-min load |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for (variant, impl), rounds in measured.items():
        wall = statistics.fmean(r["wall"] for r in rounds)
        naive = statistics.fmean(r["wall"] for r in measured[(variant, "naive")])
        loads = [x for r in rounds for x in r["load_average"]]

        def part(key, rounds=rounds):
            values = [r[key] for r in rounds if key in r]
            return f"{statistics.fmean(values):.1f}" if values else "—"

        ratio = ceiling = ""
        if impl != "naive":
            ratio = f"**{naive / wall:.1f}×**"
        if impl == "engine":
            ceiling = f"{naive / (wall - statistics.fmean(r['decide'] for r in rounds)):.1f}×"
        parts = " | ".join(part(key) for key in ("imports", "run", *PARTS))
        load = f"{min(loads):.1f}-{max(loads):.1f}"
        print(f"| {variant} | {impl} | {wall:.1f} | {parts} | {ratio} | {ceiling} | {load} |")
        rows.append({"variant": variant, "impl": impl, "wall": wall, "ratio": naive / wall, "rounds": rounds})
    elapsed = time.perf_counter() - started
    print(f"\n(benchmark took {elapsed:.0f} s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "command": " ".join([Path(sys.executable).name, *sys.argv]),
                "machine": {
                    "cpus": os.cpu_count(),
                    "platform": platform.platform(),
                    "python": platform.python_version(),
                },
                "config": config.model_dump(mode="json"),
                "rows": rows,
                "elapsed_s": elapsed,
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
