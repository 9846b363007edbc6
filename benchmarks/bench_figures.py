"""Wall time and size of each figure of the report, PNG and SVG, at a protocol's size.

Not a test: prints a table and writes JSON (default benchmarks/results/bench_figures.json).

    .venv/bin/python benchmarks/bench_figures.py [--episodes 200] [--steps 200] [--seeds 5]

The figures' inputs are synthetic (random pairs, end-effector positions, codes and losses in
the shapes an experiment of every variant would give them): what a figure costs depends on
those shapes, not on the values. The time is that of drawing and saving one figure, as the
service does on a cache miss (wall and CPU time: on a shared machine the CPU time is the steadier
of the two); loading the runs and evaluating them is bench_protocol's.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from engine.config import N_JOINTS, PAIR_DIM, ExperimentConfig  # noqa: E402
from engine.variants import VARIANTS  # noqa: E402
from evaluation.data import RunData  # noqa: E402
from evaluation.figure_data import FIRST_DIMENSION_EPISODES, WINDOW_STEPS, ControlWindow, DimensionCodes  # noqa: E402
from evaluation.report import FigureInputs, LatentColumn, table_5_2_columns  # noqa: E402
from service.artifacts import plots as figures  # noqa: E402
from service.jobs.stored_evaluation import default_checkpoints  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def synthetic_inputs(episodes: int, steps: int, seeds: int, rng: np.random.Generator) -> FigureInputs:
    config = ExperimentConfig(episodes=episodes, steps_per_episode=steps)
    n = episodes * steps

    def run(variant: str, seed: int) -> RunData:
        return RunData(
            run_id=f"{variant}-{seed}",
            variant=variant,
            seed=seed,
            config=config,
            pairs=rng.normal(size=(n, PAIR_DIM)),
            ee=rng.normal(scale=0.3, size=(n, 3)),
            episode=np.repeat(np.arange(episodes), steps),
            train_losses={e: list(rng.random(config.ae_epochs)) for e in range(episodes)},
        )

    first = {v: run(v, 0) for v in VARIANTS}
    latent = [
        LatentColumn(col, f"{col.data}-0", 0, rng.normal(size=(n, config.latent_dim)), config.kde_bandwidth)
        for col in table_5_2_columns(VARIANTS)
    ]
    per, shown = config.control_steps_per_decision, min(WINDOW_STEPS, steps)
    window = ControlWindow(
        run_id="baseline-0",
        variant="baseline",
        seed=0,
        joint=0,
        control_step_s=config.control_step_s,
        steps_per_decision=per,
        start=np.zeros(2 * N_JOINTS),
        actions=rng.normal(size=(shown, N_JOINTS)),
        position=rng.normal(size=(shown * per, N_JOINTS)),
        velocity=rng.normal(size=(shown * per, N_JOINTS)),
        commanded=rng.normal(size=(shown * per, N_JOINTS)),
    )
    early = min(FIRST_DIMENSION_EPISODES, episodes)
    return FigureInputs(
        checkpoints=default_checkpoints(episodes),
        first_runs=first,
        latent=latent,
        autoencoder_runs=[first["autoencoder"]] + [run("autoencoder", s) for s in range(1, seeds)],
        first_dimension=DimensionCodes("autoencoder-0", 0, early, 0, rng.normal(size=early * steps), 0.5),
        control_window=window,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=5, help="autoencoder runs of Fig. 5.7")
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_figures.json")
    args = parser.parse_args()
    inputs = synthetic_inputs(args.episodes, args.steps, args.seeds, np.random.default_rng(0))
    rows, totals = [], {}
    for fmt in figures.FIGURE_FORMATS:
        for name in figures.FIGURE_NAMES:
            start, cpu = time.perf_counter(), time.process_time()
            body = figures.figures(inputs, fmt, [name])[name]
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
            wall, used = totals.get(fmt, (0.0, 0.0))
            totals[fmt] = (wall + seconds, used + cpu)
            row = {"format": fmt, "figure": name, "seconds": round(seconds, 3), "cpu_s": round(cpu, 3)}
            rows.append({**row, "bytes": len(body)})
            print(f"{fmt}  {name:22s} {seconds:6.2f} s ({cpu:6.2f} s CPU)  {len(body) / 1e6:6.2f} MB", flush=True)
    for fmt, (seconds, cpu) in totals.items():
        print(f"{fmt}  every figure           {seconds:6.2f} s ({cpu:6.2f} s CPU)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "machine": platform.processor() or platform.machine(),
                "episodes": args.episodes,
                "steps": args.steps,
                "variants": len(VARIANTS),
                "dpi": figures.FIGURE_DPI,
                "figures": rows,
                "totals_s": {k: round(wall, 3) for k, (wall, _) in totals.items()},
                "totals_cpu_s": {k: round(cpu, 3) for k, (_, cpu) in totals.items()},
            },
            indent=2,
        )
        + "\n"
    )


if __name__ == "__main__":
    main()
