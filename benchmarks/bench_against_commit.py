"""The lean engine's steady-state decision step, this tree against another commit, in one hour.

Not a test: prints a table and writes JSON (default benchmarks/results/bench_against_commit.json).

    .venv/bin/python benchmarks/bench_against_commit.py REV [--variants pca autoencoder] [--steps 60] [--rounds 3]

A VM's speed drifts from one hour to the next (docs/performance.md), so two figures measured
at different times cannot tell whether a change made the engine faster. This checks ``REV`` out
into a temporary git worktree and runs both trees alternately, round after round, each in a
fresh child process (tools.other_tree): the strategy of ``bench_decision_step.setup`` (engine, ``search: lean``,
K = 20, L = 50, on the variant's own cached history), 3 unmeasured steps, then ``--steps`` measured
decision steps (``measure_steps``: decide + physics, wall time). The child reports its actions,
so the table also says whether both trees computed the same trajectory.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.other_tree import commit, enter, run_child, worktree  # noqa: E402

WARMUP = 3


def child(tree: str, variant: str, steps: int, history_path: str) -> None:
    """One measurement with ``tree``'s code (its packages come first on sys.path): its own
    ``bench_decision_step.setup`` and ``measure_steps``."""
    enter(tree)
    from benchmarks.bench_decision_step import measure_steps, setup

    strategy, config, history, *_ = setup(variant, "fast-lean", history_path, 50, 20, 1)  # its extras vary
    row = measure_steps(strategy, config, history, steps, WARMUP, 0.0)
    print(json.dumps({k: row[k] for k in ("decide", "physics", "actions")}))


def measure(tree: Path, variant: str, steps: int, history_path: Path) -> dict:
    return run_child(__file__, tree, variant, steps, history_path)


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] == ["--child"]:
        tree, variant, steps, history_path = sys.argv[2:6]
        child(tree, variant, int(steps), history_path)
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare this tree with, e.g. HEAD~1")
    parser.add_argument("--variants", nargs="+", choices=["pca", "autoencoder"], default=["pca", "autoencoder"])
    parser.add_argument("--steps", type=int, default=60, help="measured decision steps per child")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two trees per variant")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_against_commit.json")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be >= 1")
    try:
        rev = commit(args.rev)
    except ValueError as error:
        parser.error(f"rev: {error}")

    from benchmarks.bench_decision_step import load_history

    histories = {variant: load_history(variant, 50, 1)[1] for variant in args.variants}
    rows: list[dict] = []
    with worktree(rev) as other:
        for variant in args.variants:
            for round_ in range(args.rounds):
                for name, tree in ((rev[:7], other), ("this tree", ROOT)):
                    r = measure(tree, variant, args.steps, histories[variant])
                    rows.append({"variant": variant, "round": round_, "tree": name, **r})
                    print(
                        f"{variant:12} round {round_}  {name:10} decide {r['decide']:6.2f} ms"
                        f"  physics {r['physics']:6.2f} ms",
                        flush=True,
                    )

    print(
        f"\nms per decision step (decide + physics) over {args.rounds} alternating rounds of {args.steps} steps:"
        " median, and the minimum (the round least disturbed by the host)"
    )
    print(
        f"{'variant':12} {rev[:7] + ' med':>12} {'this med':>10} {'ratio':>7} {rev[:7] + ' min':>12} {'this min':>10}"
        f" {'ratio':>7}  same trajectory"
    )
    summary = []
    for variant in args.variants:
        mine = [r for r in rows if r["variant"] == variant]
        theirs, ours = ([r["decide"] + r["physics"] for r in mine if r["tree"] == t] for t in (rev[:7], "this tree"))
        same = len({json.dumps(r["actions"]) for r in mine}) == 1
        (a, b), (c, d) = (statistics.median(theirs), statistics.median(ours)), (min(theirs), min(ours))
        summary.append(
            {
                "variant": variant,
                "rev_median_ms": a,
                "this_median_ms": b,
                "rev_min_ms": c,
                "this_min_ms": d,
                "same_trajectory": same,
            }
        )
        print(
            f"{variant:12} {a:12.2f} {b:10.2f} {a / b:6.2f}x {c:12.2f} {d:10.2f} {c / d:6.2f}x"
            f"  {'yes' if same else 'NO'}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "date": dt.datetime.now(dt.UTC).isoformat(),
                "rev": rev,
                "command": " ".join(["python", "benchmarks/bench_against_commit.py", *sys.argv[1:]]),
                "summary": summary,
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
