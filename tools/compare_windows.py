"""Coverage at the end of short runs of baseline, pca, autoencoder and max_speed, as a markdown table.

Not a test: a small comparison of what the novelty variants explore, run on this tree's engine
and, with ``--rev``, on another commit's (checked out into a temporary git worktree), so that a
change of the algorithm can be seen in what it explores. Each run is one child process with its
tree's packages first on ``sys.path`` (tools.other_tree); the metrics are this tree's
(``evaluation.metrics``), on all pairs of a run:

- joint-grid cells: occupied cells of ``metrics.joint_grid_cells`` (4 bins per joint, 7 joints,
  over the joint limits), and the fraction of the 10^4 cells of 10 bins over joints 1-4;
- EE voxels: occupied 5 cm voxels of the end effector (``metrics.workspace_voxels``);
- kNN entropy: ``metrics.knn_entropy`` of the 21-D (state, action) pairs, in nats.

    .venv/bin/python tools/compare_windows.py [--rev REV] [--episodes 30] [--steps 50] \\
        [--kde-window 5] [--pca-window 10] [--seeds 1 2 3] [--search cma] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from tools.other_tree import commit, enter, run_child, worktree  # noqa: E402

VARIANTS = ("baseline", "pca", "autoencoder", "max_speed")
COLUMNS = [f"q{i}" for i in range(1, 8)] + [f"dq{i}" for i in range(1, 8)] + [f"a{i}" for i in range(1, 8)]
COLUMNS += ["ee_x", "ee_y", "ee_z"]
FINE_JOINTS, FINE_BINS = 4, 10  # the grid: joints 1-4, 10 bins each over their limits


def child(tree: str, variant: str, config_json: str, out: str) -> None:
    """One run of ``tree``'s engine; its pairs (q, dq, a, ee: n x 24) saved to ``out``."""
    enter(tree)
    import pyarrow as pa

    from engine.config import ExperimentConfig
    from engine.runner import JobSpec, run_job

    config = ExperimentConfig.model_validate_json(config_json)
    table = pa.concat_tables([r.pairs for r in run_job(JobSpec("compare", variant, config))])
    np.save(out, np.column_stack([table.column(c).to_numpy() for c in COLUMNS]))
    print(json.dumps(out))


def run_one(tree: Path, variant: str, config, tmp: Path) -> tuple[np.ndarray, float]:
    out = tmp / f"{tree.name}-{variant}-{config.seed}.npy"
    start = time.perf_counter()
    run_child(__file__, tree, variant, config.model_dump_json(), out)
    return np.load(out), time.perf_counter() - start


def coverage(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> dict[str, float]:
    from evaluation import metrics

    q, pairs, ee = rows[:, :7], rows[:, :21], rows[:, 21:24]
    fine = metrics.joint_grid_cells(q[:, :FINE_JOINTS], lower[:FINE_JOINTS], upper[:FINE_JOINTS], bins=FINE_BINS)
    return {
        "joint_cells": metrics.joint_grid_cells(q, lower, upper),
        "joint_fraction": fine / FINE_BINS**FINE_JOINTS,
        "ee_voxels": metrics.workspace_voxels(ee),
        "knn_entropy": metrics.knn_entropy(pairs),
        "mean_abs_action_deg": float(np.degrees(np.abs(pairs[:, 14:])).mean()),
    }


def measure(tree: Path, args: argparse.Namespace, tmp: Path) -> dict[str, list[dict]]:
    from engine.config import ExperimentConfig
    from engine.env import KukaEnv

    configs = {
        seed: ExperimentConfig(
            episodes=args.episodes,
            steps_per_episode=args.steps,
            seed=seed,
            kde_window_episodes=args.kde_window,
            pca_window_episodes=args.pca_window,
            search=args.search,
        )
        for seed in args.seeds
    }
    env = KukaEnv(configs[args.seeds[0]])
    lower, upper = env.lower, env.upper
    env.close()
    jobs = [(variant, seed) for variant in VARIANTS for seed in args.seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(lambda job: run_one(tree, job[0], configs[job[1]], tmp), jobs))
    results: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for (variant, seed), (rows, seconds) in zip(jobs, runs, strict=True):
        results[variant].append({"seed": seed, "seconds": seconds, **coverage(rows, lower, upper)})
        print(f"  {tree}: {variant} seed {seed}: {seconds:.0f} s", file=sys.stderr, flush=True)
    return results


def cell(values: list[float], digits: int) -> str:
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


METRICS = (  # key, heading, digits
    ("joint_cells", "joint-grid cells (4 bins x 7 joints)", 1),
    ("joint_fraction", "joint-grid fraction (10 bins x joints 1-4)", 4),
    ("ee_voxels", "EE voxels (5 cm)", 1),
    ("knn_entropy", "kNN entropy (nats)", 2),
    ("mean_abs_action_deg", "mean abs(a) (deg/s)", 2),
)


def table(measured: dict[str, dict[str, list[dict]]]) -> str:
    lines = [
        "| tree | variant | " + " | ".join(h for _, h, _ in METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    for tree, results in measured.items():
        for variant, rows in results.items():
            cells = [cell([r[key] for r in rows], digits) for key, _, digits in METRICS]
            lines.append(f"| {tree} | {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] == ["--child"]:
        child(*sys.argv[2:6])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", help="also measure this commit (in a temporary git worktree), first")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--kde-window", type=int, default=5, help="K, episodes")
    parser.add_argument("--pca-window", type=int, default=10, help="L, episodes")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--search", choices=("cma", "lean"), default="cma")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.jobs < 1 or min(args.seeds) < 0:
        parser.error("--episodes, --steps and --jobs must be >= 1, seeds >= 0")
    started = time.perf_counter()
    measured: dict[str, dict[str, list[dict]]] = {}
    with tempfile.TemporaryDirectory(prefix="sanex-compare-") as tmp:
        if args.rev:
            try:
                rev = commit(args.rev)
            except ValueError as error:
                parser.error(f"rev: {error}")
            with worktree(rev) as other:
                measured[other.name] = measure(other, args, Path(tmp))
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True)
        measured[f"{head.stdout.strip()}{'+' if dirty.stdout.strip() else ''} (this tree)"] = measure(
            ROOT, args, Path(tmp)
        )
    print(
        f"{args.episodes} episodes x {args.steps} steps, K = {args.kde_window}, L = {args.pca_window}, "
        f"search {args.search}, seeds {' '.join(map(str, args.seeds))}; coverage of all pairs at the end, "
        f"mean ± sd over the seeds ({time.perf_counter() - started:.0f} s)"
    )
    print()
    print(table(measured))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
