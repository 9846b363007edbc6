"""Are this tree's runs bit-identical to another commit's? Pairs, control steps and checkpoints.

Not a test (a change of what the engine computes, made on purpose, must not fail CI): a script
that prints one digest row per (variant, search) for both trees and says whether they agree.

    .venv/bin/python tools/check_identical.py REV [--episodes 3] [--steps 12] [--seed 3]

``REV`` is checked out into a temporary git worktree; each tree runs every variant with both
searches in a child process with its own packages first on ``sys.path`` (tools.other_tree; the
engine lived in ``workers/`` before the renovation, in ``engine/`` since). Every job also runs a second time
resumed from its first episode's checkpoint, and that resumed run must equal the whole one.
A variant the other commit lacks is listed as new: its resume is checked, it has nothing to equal.
A checkpoint is compared by content (arrays, tensors and scalars, walked in order), so two
pickles of the same state from differently named modules still agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.other_tree import commit, enter, run_child, worktree  # noqa: E402

SEARCHES = ("cma", "lean")


def _canonical(value: Any, out: hashlib._Hash) -> None:
    """Feed ``value``'s content into ``out``, independent of pickling details."""
    import numpy as np
    import torch

    if isinstance(value, dict):
        for key in value:
            out.update(repr(key).encode())
            _canonical(value[key], out)
    elif isinstance(value, list | tuple):
        out.update(f"seq{len(value)}".encode())
        for item in value:
            _canonical(item, out)
    elif isinstance(value, torch.Tensor):
        _canonical(value.detach().cpu().numpy(), out)
    elif isinstance(value, np.ndarray) and value.dtype == object:  # strings: their text, not their pointers
        out.update(repr(value.tolist()).encode())
    elif isinstance(value, np.ndarray):
        out.update(f"{value.dtype}{value.shape}".encode())
        out.update(np.ascontiguousarray(value).tobytes())
    else:
        out.update(repr(value).encode())


def child(tree: str, episodes: int, steps: int, seed: int) -> None:
    """Digests of every (variant, search) job of ``tree``'s engine, printed as one JSON line."""
    enter(tree)
    try:
        from engine.config import ExperimentConfig
        from engine.runner import JobSpec, ResumeState, run_job
        from engine.variants import VARIANTS
    except ImportError:  # before the renovation
        from workers.config import VARIANTS, ExperimentConfig
        from workers.runner import JobSpec, ResumeState, run_job
    import pyarrow as pa

    def table_digest(table: pa.Table) -> str:
        out = hashlib.sha256()
        _canonical({name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}, out)
        return out.hexdigest()[:16]

    def digest(results: list) -> dict[str, str]:
        pairs = pa.concat_tables([r.pairs for r in results])
        control = pa.concat_tables([r.control_steps for r in results])
        checkpoints = hashlib.sha256()
        for r in results:
            _canonical(pickle.loads(r.checkpoint), checkpoints)
        return {
            "pairs": table_digest(pairs),
            "control_steps": table_digest(control),
            "checkpoints": checkpoints.hexdigest()[:16],
        }

    rows = {}
    for variant in VARIANTS:
        for search in SEARCHES:
            config = ExperimentConfig(
                episodes=episodes,
                steps_per_episode=steps,
                seed=seed,
                search=search,
                kde_window_episodes=2,
                pca_window_episodes=2,
            )
            spec = JobSpec(run_id="identical", variant=variant, config=config)
            whole = list(run_job(spec))
            resume = ResumeState(next_episode=1, pairs=whole[0].pairs, checkpoint=whole[0].checkpoint)
            resumed = whole[:1] + list(run_job(spec, resume))
            rows[f"{variant}/{search}"] = {**digest(whole), "resumed_equal": digest(resumed) == digest(whole)}
    print(json.dumps(rows))


def run_tree(tree: Path, args: argparse.Namespace) -> dict:
    return run_child(__file__, tree, args.episodes, args.steps, args.seed)


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] == ["--child"]:
        tree, episodes, steps, seed = sys.argv[2:6]
        child(tree, int(episodes), int(steps), int(seed))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare this tree with")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    if args.episodes < 2 or args.steps < 1 or args.seed < 0:
        parser.error("--episodes must be >= 2 (a resume needs one), --steps >= 1, --seed >= 0")
    try:
        rev = commit(args.rev)
    except ValueError as error:
        parser.error(f"rev: {error}")
    with worktree(rev) as other:
        theirs = run_tree(other, args)
    ours = run_tree(ROOT, args)
    print(f"{args.episodes} episodes x {args.steps} steps, seed {args.seed}; {rev[:7]} against this tree")
    print(f"{'job':24} {'pairs':>18} {'control steps':>18} {'checkpoints':>18}  resume  identical")
    failures = 0
    for job, row in ours.items():
        other_row = theirs.get(job)
        same = other_row is None or all(row[k] == other_row[k] for k in ("pairs", "control_steps", "checkpoints"))
        failures += not (same and row["resumed_equal"])
        verdict = "new" if other_row is None else "yes" if same else "NO"
        print(
            f"{job:24} {row['pairs']:>18} {row['control_steps']:>18} {row['checkpoints']:>18}  "
            f"{'ok' if row['resumed_equal'] else 'DIFF':6}  {verdict}"
        )
    print("all identical" if not failures else f"{failures} job(s) differ")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
