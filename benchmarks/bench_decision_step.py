"""Cost of one decision step at the thesis' window sizes: naive reference vs fast engine (cma, lean).

Not a test: prints tables and writes JSON (default benchmarks/results/bench_decision_step.json).

    .venv/bin/python benchmarks/bench_decision_step.py [--steps 200] [--rounds 3] [--sweep-steps 15] [--out FILE]

(``--training-sizes`` and ``--episode-indices`` shorten the autoencoder tables for a smoke run.)

Setting: the thesis' config (K = 20, L = 50, M = 200, popsize 16, 50 iterations, sigma0 0.25,
bandwidth 0.5) at steady state, i.e. with full windows: the history is 50 episodes x 200
decision steps of the variant's own run in the engine (novelty variants with ``search: lean``),
recorded once per variant in PyBullet and cached under benchmarks/results/, so
that the windows hold what they hold in a real run at episode 50. (``--history-from baseline``
fills every variant's windows with the baseline's run instead, the setting of the earliest
figures: it flatters pca's KDE, whose bound then leaves out more of the window, and
burdens its physics, the search driving the arm into limits the baseline never reached.)
Each configuration then runs in a fresh process
(its peak RSS is its own): it hears one episode end on that history (the autoencoder trains;
the engine sums its PCA window afresh, or encodes the autoencoder's KDE window once for
``search: lean``; a throwaway instance hears one on two episodes first, so that the process's
one-time costs are not counted as fitting), then takes ``--warmup`` unmeasured and ``--steps``
measured decision steps in PyBullet from the initial configuration: by default a whole episode
(M = 200), since the physics of a step grows as the arm drives joints into their limits later
in an episode. Each step's pair joins the history, as in a run, so the windows slide: at every
step the KDE window is the last K x M pairs and pca's PCA is refitted on the last L x M. The
main table runs ``--rounds`` times (default 3), round r measuring the episode of seed + r, and
shows each configuration's mean, with the total ratio of every round: a VM's speed drifts
within minutes, and physics depends on the trajectory, so one episode per configuration is a
noisy sample.

Split of a decision step (ms):
  physics  env.step: 20 control steps x 12 substeps
  fit      the fits inside the step (naive: sklearn's PCA and KDE fitted afresh; engine:
           prepare_window, i.e. the PCA refitted from the window's slid sums, the KDE window's
           codes and the GaussianKDE refitted on them) + the episode-end fit amortised over M
           steps (the autoencoder's training; engine: the PCA window's sums afresh, the lean
           autoencoder's window codes)
  encode   codes of the candidates (and, naive, of the KDE window every step)
  density  the KDE evaluation (engine: engine.density.GaussianKDE.near, once per search,
           and log_density on the prepared window; naive: sklearn's KernelDensity.score_samples)
  search   the rest of the decision: pycma's or the lean search's own bookkeeping
  decide   choose_action as a whole = (fit inside the step) + encode + density + search
  total    decide + physics + amortised episode-end fit
The ratio naive/fast is given on "decide" and on "total"; "equal physics" is the total ratio
had the fast engine's trajectory the naive one's physics, naive total / (naive physics + fast
fit + fast decide): physics depends on the trajectory, not the implementation, and where the
actions differ (``search: lean``) one episode's trajectories can differ widely in physics;
"ceiling" is the total ratio a decision of zero cost would reach: naive total / (fast physics
+ fast fit). "queries" = candidates scored by the
KDE per decision step (the feasible ones); "kernels" = query x point kernels computed per
decision step (naive: every query against the whole window).

Also: the cost per decision step vs the KDE window K = 5, 10, 20, 40 (K = 40 reuses the
cached 50 episodes); the autoencoder's end-of-episode training time vs the number of pairs
up to 40,000 (= 200 episodes x 200 steps; beyond the 50 recorded episodes the history is
tiled cyclically: training time depends on the count, not on the values); and the
autoencoder's cost per episode vs the episode index e (training on e x M pairs + M decision
steps with a window of min(e, K) episodes + physics).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from engine.autoencoder import AutoencoderEncoder  # noqa: E402
from engine.config import ExperimentConfig  # noqa: E402
from engine.density import GaussianKDE  # noqa: E402
from engine.encoders import CandidateEncoder  # noqa: E402
from engine.env import KukaEnv  # noqa: E402
from engine.runner import JobSpec, configure_determinism, run_job  # noqa: E402
from engine.strategies import (  # noqa: E402
    History,
    make_strategy,
    novelty,  # noqa: E402
)
from engine.variants import NOVELTY_VARIANTS  # noqa: E402
from reference.compression import Autoencoder  # noqa: E402
from reference.exploration import NoveltyExplorer, make_explorer  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
PAIR_COLUMNS = [f"q{i}" for i in range(1, 8)] + [f"dq{i}" for i in range(1, 8)] + [f"a{i}" for i in range(1, 8)]
IMPLS = ("naive", "fast-cma", "fast-lean")
PARTS = ("physics", "fit", "encode", "density", "search", "decide", "total")
SUFFIX = {"call": "KDE per call", "split": "split"}  # task_row's kde_refit -> the row's label


# -- the history --------------------------------------------------------------------------
def load_history(variant: str, episodes: int, seed: int) -> tuple[np.ndarray, Path]:
    """(episodes, 200, 21) pairs of the engine's run of ``variant`` in PyBullet (a novelty
    variant with ``search: lean``), cached as .npy."""
    config = ExperimentConfig(episodes=episodes, seed=seed, search="lean")
    search = "_lean" if variant in NOVELTY_VARIANTS else ""
    path = RESULTS / f"history_{variant}{search}_e{episodes}_m{config.steps_per_episode}_seed{seed}.npy"
    if path.exists():
        return np.load(path), path
    RESULTS.mkdir(parents=True, exist_ok=True)
    print(
        f"recording {episodes} {variant} episodes x {config.steps_per_episode} steps in PyBullet -> {path}", flush=True
    )
    start = time.perf_counter()
    episodes_pairs = []
    for result in run_job(JobSpec("bench-history", variant, config)):
        episodes_pairs.append(np.column_stack([result.pairs.column(c).to_numpy() for c in PAIR_COLUMNS]))
        if len(episodes_pairs) % 10 == 0:
            print(f"  {len(episodes_pairs)}/{episodes} episodes, {time.perf_counter() - start:.0f} s", flush=True)
    pairs = np.stack(episodes_pairs)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, pairs)
    os.replace(tmp, path)
    print(f"  recorded in {time.perf_counter() - start:.1f} s", flush=True)
    return pairs, path


def tiled(history: np.ndarray, episodes: int) -> list[np.ndarray]:
    return [history[i % len(history)] for i in range(episodes)]


# -- one measurement (runs in a child process) ----------------------------------------------
class Timer:
    """Accumulates the seconds spent in the wrapped callables, and the rows of their first argument."""

    def __init__(self, fn=None, count_rows: bool = True):
        self.fn, self.count_rows, self.seconds, self.rows = fn, count_rows, 0.0, 0

    def __call__(self, *args, **kwargs):
        return self.run(self.fn, *args, **kwargs)

    def wrap(self, fn):
        """``fn``, timed into this timer's totals."""
        return lambda *args, **kwargs: self.run(fn, *args, **kwargs)

    def run(self, fn, *args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            if self.count_rows:
                self.rows += len(args[0])


def make(variant: str, impl: str, config: ExperimentConfig, kde_refit: str = "step"):
    """The engine's strategy, or for ``naive`` the reference's explorer (reference.exploration)."""
    if impl == "naive":
        return make_explorer(variant, config, kde_refit)
    rng = np.random.default_rng(config.seed)
    return make_strategy(variant, config.model_copy(update={"search": impl.removeprefix("fast-")}), rng)


def is_engine_novelty(strategy) -> bool:
    return isinstance(strategy, novelty.NoveltyStrategy)


def replay_buffer(strategy, history: History):
    """R as ``strategy`` takes it: the engine's History, or the reference's array of the pairs."""
    return history.all() if isinstance(strategy, NoveltyExplorer) else history


def measure_steps(
    strategy,
    config: ExperimentConfig,
    history: History,
    steps: int,
    warmup: int,
    episode_fit_s: float,
    split: bool = False,
) -> dict:
    """Decision steps in PyBullet from the initial state; ms per step, split as in the module doc.

    The engine's search runs compiled, encoding and KDE included (engine.kernels), so its
    encode and density are not measured (NaN) unless ``split``: then the candidates' encoder and
    the KDE are timed wrappers, which the objective cannot compile, and the search runs the same
    steps from Python (the same actions: tests/test_engine.py)."""
    naive = isinstance(strategy, NoveltyExplorer)
    density = encode = kde = prepare = None
    views: list[GaussianKDE] = []
    if is_engine_novelty(strategy):
        # Each decision step prepares its window (prepare_window: the in-step fit, timed) and
        # refits the strategy's one GaussianKDE in place; each search orders it about its
        # candidates (GaussianKDE.near) and scores them on that copy. Both count as density,
        # timed on the instance, as is each decision step's candidate encoder (made once per
        # search, called per population).
        prepare = strategy.prepare_window = Timer(strategy.prepare_window, count_rows=False)
        kde = strategy.kde
        if not isinstance(kde, GaussianKDE):
            raise RuntimeError(f"{type(strategy).__name__} has no prepared GaussianKDE (kde = {kde!r})")
        density, ordering, near = Timer(), Timer(count_rows=False), kde.near

        def timed_near(reference):
            view = ordering.run(near, reference)
            if split:
                view.log_density = density.wrap(view.log_density)
            views.append(view)
            return view

        kde.near = timed_near
        encode = Timer()
        if split:
            make_encoder = strategy.candidate_encoder
            strategy.candidate_encoder = lambda state: CandidateEncoder(encode.wrap(make_encoder(state)))
    load_before = os.getloadavg()[0]
    env = KukaEnv(config)
    state = env.reset()
    decide = physics = 0.0
    actions = []
    try:
        for step in range(warmup + steps):
            if step == warmup:  # start the clocks
                decide = physics = 0.0
                if naive:
                    strategy.timings.clear()
                    strategy.queries = 0
                for t in (density, ordering, encode, prepare) if kde is not None else ():
                    t.seconds, t.rows = 0.0, 0
                views.clear()
            t0 = time.perf_counter()
            choice = strategy.choose_action(state, replay_buffer(strategy, history))
            t1 = time.perf_counter()
            history.append(np.concatenate([state, choice.action]))  # it joins R, as in engine.runner
            state = env.step(choice.action).next_state
            t2 = time.perf_counter()
            decide, physics = decide + t1 - t0, physics + t2 - t1
            if step >= warmup:
                actions.append(choice.action.tolist())
    finally:
        env.close()
        if kde is not None:  # unwrap: the class' methods again
            del kde.near, strategy.prepare_window
            if split:
                del strategy.candidate_encoder
    if kde is not None and strategy.kde is not kde:
        raise RuntimeError("the KDE was replaced during the measurement: its calls were not all timed")
    if naive:
        fit_in_step, enc, dens = (strategy.timings.get(k, 0.0) for k in ("fit", "encode", "density"))
        queries = strategy.queries
        window = strategy.window_codes
        kernels = queries * (len(window) if window is not None else 0)  # every query against the whole window
    else:
        fit_in_step = prepare.seconds if prepare is not None else 0.0
        enc, dens = (encode.seconds, density.seconds + ordering.seconds) if kde is not None else (0.0, 0.0)
        if kde is not None and not split:
            enc = dens = math.nan
        queries = sum(view.queries for view in views)
        kernels = sum(view.kernel_evaluations for view in views)
    per = lambda s: 1e3 * s / steps  # noqa: E731
    amortised_fit = 1e3 * episode_fit_s / config.steps_per_episode
    return {
        "physics": per(physics),
        "fit": per(fit_in_step) + amortised_fit,
        "fit_in_step": per(fit_in_step),
        "fit_episode_end_amortised": amortised_fit,
        "encode": per(enc),
        "density": per(dens),
        "search": per(decide - fit_in_step - enc - dens),  # NaN where encode and density are
        "decide": per(decide),
        "total": per(decide + physics) + amortised_fit,
        "queries": queries / steps,
        "kernels": kernels / steps,
        "episode_end_fit_s": episode_fit_s,
        "steps": steps,
        "load_average": [load_before, os.getloadavg()[0]],
        "actions": actions,
    }


def setup(
    variant: str, impl: str, history_path: str, episodes: int, kde_window: int, seed: int, kde_refit: str = "step"
):
    """A strategy that has just heard the end of episode ``episodes - 1`` of the cached history.

    Returns (strategy, config, history, seconds of the episode end)."""
    configure_determinism()
    config = ExperimentConfig(seed=seed, kde_window_episodes=kde_window)
    recorded = np.load(history_path)
    # Warm-up on another instance: a process's first episode end and window pay once what a
    # run pays once (imports, numba's cache, torch's first calls), not every time.
    warm, warm_history = make(variant, impl, config, kde_refit), History(np.concatenate(tiled(recorded, 2)))
    warm.end_episode(replay_buffer(warm, warm_history))
    if isinstance(warm, novelty.NoveltyStrategy):
        warm.prepare_window(warm_history)
    strategy = make(variant, impl, config, kde_refit)
    history = History(np.concatenate(tiled(recorded, episodes)))
    start = time.perf_counter()
    strategy.end_episode(replay_buffer(strategy, history))
    fit_s = time.perf_counter() - start
    if is_engine_novelty(strategy):
        strategy.prepare_window(history)  # its GaussianKDE, which measure_steps times (the first step redoes it)
    return strategy, config, history, fit_s


def task_row(
    variant: str,
    impl: str,
    history_path: str,
    episodes: int,
    seed: int,
    steps: int,
    warmup: int,
    kde_refit: str = "step",
) -> dict:
    """One configuration; ``kde_refit`` "call" refits the naive reference's KDE per call,
    "split" measures the engine's split (measure_steps)."""
    split = kde_refit == "split"
    refit = "step" if split else kde_refit
    strategy, config, history, fit_s = setup(variant, impl, history_path, episodes, 20, seed, refit)
    row = measure_steps(strategy, config, history, steps, warmup, fit_s, split=split)
    row.update(
        variant=variant,
        impl=impl if kde_refit == "step" else f"{impl} ({SUFFIX[kde_refit]})",
        kde_refit=kde_refit,
        window_points=config.kde_window_pairs,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )
    return row


def task_window_sweep(
    variant: str, history_path: str, episodes: int, seed: int, steps: int, warmup: int, windows: list[int]
) -> list[dict]:
    rows = []
    for k in windows:
        for impl in IMPLS:
            strategy, config, history, fit_s = setup(variant, impl, history_path, episodes, k, seed)
            row = measure_steps(strategy, config, history, steps, warmup, fit_s)
            row.pop("actions")
            rows.append({"variant": variant, "impl": impl, "K": k, **row})
    return rows


def task_autoencoder_episodes(history_path: str, seed: int, steps: int, warmup: int, indices: list[int]) -> list[dict]:
    """Cost of episode e (e episodes already in the history): M decision steps + the training at its
    end, each implementation training its own way (the naive reference by autograd; the weights
    are the same bit for bit)."""
    rows = []
    for e in indices:
        for impl in IMPLS:
            strategy, config, history, train_s = setup("autoencoder", impl, history_path, e, 20, seed)
            m = config.steps_per_episode
            row = measure_steps(strategy, config, history, steps, warmup, 0.0)
            rows.append(
                {
                    "episode_index": e,
                    "impl": impl,
                    "pairs_trained": e * m,
                    "train_s": train_s,
                    "decide_ms": row["decide"],
                    "physics_ms": row["physics"],
                    "episode_s": m * (row["decide"] + row["physics"]) / 1e3 + train_s,
                }
            )
    return rows


def task_training_sizes(history_path: str, seed: int, sizes: list[int]) -> list[dict]:
    """The autoencoder's training at each size, from the same initial weights: the naive
    reference's (autograd, Adam.step), the engine's for ``search: cma`` (the same kernels by hand)
    and for ``search: lean`` (compiled, engine.kernels.train_autoencoder)."""
    configure_determinism()
    pairs = np.concatenate(tiled(np.load(history_path), max(sizes) // 200 + 1))
    config = ExperimentConfig(seed=seed)

    def training(name: str, init_seed: int):
        """A fresh autoencoder's training, (pairs, seed) -> None."""
        if name == "naive_train_s":
            return Autoencoder(config, init_seed).train
        return functools.partial(AutoencoderEncoder(config, init_seed).train, torch_exact=name == "train_s")

    names = ("naive_train_s", "train_s", "lean_train_s")
    for name in names:  # warm-up: torch's first calls and numba's cache load, once
        training(name, seed)(pairs[: config.ae_batch_size], seed=seed)
    rows = []
    for n in sizes:
        seconds = {}
        for name in names:
            train = training(name, seed + 1)
            start = time.perf_counter()
            train(pairs[:n], seed=seed + 2)
            seconds[name] = time.perf_counter() - start
        rows.append({"pairs": n, **seconds})
    return rows


# -- the parent: run everything, print, write JSON -------------------------------------------
def mean_row(rounds: list[dict]) -> dict:
    """One configuration over the rounds: ms per step and counts averaged (every round measures
    the same number of steps), the largest peak RSS, the load averages' range; the rounds
    themselves under "per_round" and their actions, round by round, under "actions"."""
    row = dict(rounds[0])
    for key in (
        *PARTS,
        "fit_in_step",
        "fit_episode_end_amortised",
        "queries",
        "kernels",
        "episode_end_fit_s",
    ):
        row[key] = statistics.fmean(r[key] for r in rounds)
    row["peak_rss_mb"] = max(r["peak_rss_mb"] for r in rounds)
    loads = [x for r in rounds for x in r["load_average"]]
    row["load_average"] = [min(loads), max(loads)]
    row["actions"] = [r["actions"] for r in rounds]
    row["per_round"] = rounds
    return row


def without_nan(value):
    """``value`` with each NaN (a part not measured) as None: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: without_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [without_nan(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


def in_child(fn, *args, **kwargs):
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"), max_tasks_per_child=1) as pool:
        return pool.submit(fn, *args, **kwargs).result()


def fmt_row(cells, widths):
    return "  ".join(
        str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=False))
    )


def ratio(slow: dict, fast: dict, compare_actions: bool = True) -> dict:
    """slow / fast for two ``mean_row`` rows (module doc: decide, total, equal physics, ceiling),
    the total ratio of each round, and whether their actions were the same in every round."""
    return {
        "decide": slow["decide"] / fast["decide"],
        "total": slow["total"] / fast["total"],
        "total_per_round": [
            a["total"] / b["total"] for a, b in zip(slow["per_round"], fast["per_round"], strict=False)
        ],
        "equal_physics": slow["total"] / (slow["physics"] + fast["fit"] + fast["decide"]),
        "ceiling": slow["total"] / (fast["physics"] + fast["fit"]),
        "identical_actions": slow["actions"] == fast["actions"] if compare_actions else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--steps",
        type=int,
        default=ExperimentConfig().steps_per_episode,
        help="measured decision steps per configuration (main table; default one episode, M)",
    )
    parser.add_argument("--sweep-steps", type=int, default=15, help="measured decision steps per point of the sweeps")
    parser.add_argument("--warmup", type=int, default=2, help="unmeasured decision steps first")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="rounds of the main table, one after the other; round r measures the episode of seed "
        "seed + r (the histories stay those of seed)",
    )
    parser.add_argument("--history-episodes", type=int, default=50, help="episodes recorded for the history (L = 50)")
    parser.add_argument(
        "--history-from",
        choices=("own", "baseline"),
        default="own",
        help="whose run fills the windows: each variant's own (default) or the baseline's",
    )
    parser.add_argument(
        "--training-sizes",
        type=int,
        nargs="+",
        default=[200, 2_000, 4_000, 10_000, 20_000, 40_000],
        metavar="PAIRS",
        help="pair counts of the autoencoder training table",
    )
    parser.add_argument(
        "--episode-indices",
        type=int,
        nargs="+",
        default=[1, 5, 10, 20, 50, 100, 200],
        metavar="E",
        help="episode indices of the autoencoder's cost-per-episode table",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_decision_step.json")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.sweep_steps < 1 or args.rounds < 1 or args.history_episodes < 40:
        parser.error("--steps, --sweep-steps and --rounds must be >= 1, --history-episodes >= 40 (the K = 40 point)")
    if min(args.training_sizes) < 1 or min(args.episode_indices) < 1:
        parser.error("--training-sizes and --episode-indices must be >= 1")

    started = time.perf_counter()
    e, s, w = args.history_episodes, args.seed, args.warmup
    hp = {
        v: str(load_history(v if args.history_from == "own" else "baseline", e, s)[1])
        for v in ("baseline", "pca", "autoencoder")
    }

    # 1. Steady state, thesis windows.
    plan = [("baseline", "engine", "step")] + [(v, i, "step") for v in ("pca", "autoencoder") for i in IMPLS]
    plan += [(v, "naive", "call") for v in ("pca", "autoencoder")] + [
        (v, "fast-lean", "split") for v in ("pca", "autoencoder")
    ]
    measured: dict[tuple[str, str], list[dict]] = {}
    for round_ in range(args.rounds):
        for variant, impl, refit in plan:
            print(
                f"round {round_ + 1}/{args.rounds}: measuring {variant} / {impl}"
                f"{f' ({SUFFIX[refit]})' if refit in SUFFIX else ''} ...",
                flush=True,
            )
            row = in_child(
                task_row,
                variant,
                "fast-cma" if impl == "engine" else impl,
                hp[variant],
                e,
                s + round_,
                args.steps,
                w,
                refit,
            )
            if impl == "engine":
                row["impl"] = "engine"
            measured.setdefault((variant, row["impl"]), []).append(row)
    rows = [mean_row(r) for r in measured.values()]
    # 2. Window sweep, 3. autoencoder training sizes and cost per episode.
    print("measuring the KDE window sweep ...", flush=True)
    sweep = [
        r
        for v in ("pca", "autoencoder")
        for r in in_child(task_window_sweep, v, hp[v], e, s, args.sweep_steps, w, [5, 10, 20, 40])
    ]
    print("measuring autoencoder training sizes ...", flush=True)
    training = in_child(task_training_sizes, hp["autoencoder"], s, args.training_sizes)
    print("measuring the autoencoder's cost per episode ...", flush=True)
    per_episode = in_child(task_autoencoder_episodes, hp["autoencoder"], s, args.sweep_steps, w, args.episode_indices)

    by = {(r["variant"], r["impl"]): r for r in rows}
    ratios = {}
    for variant in ("pca", "autoencoder"):
        naive = by[(variant, "naive")]
        for fast in ("fast-cma", "fast-lean"):
            ratios[f"{variant} naive/{fast}"] = ratio(naive, by[(variant, fast)])
        ratios[f"{variant} naive(KDE per call)/fast-lean"] = ratio(
            by[(variant, "naive (KDE per call)")], by[(variant, "fast-lean")], compare_actions=False
        )
        # the uncompiled run of the same search: what compiling it saves (and the same actions)
        ratios[f"{variant} fast-lean(split)/fast-lean"] = ratio(
            by[(variant, "fast-lean (split)")], by[(variant, "fast-lean")]
        )

    # -- print --
    print()
    print(
        f"ms per decision step at steady state (K = 20: {by[('pca', 'naive')]['window_points']} KDE points, "
        f"L = 50; popsize 16, 50 iterations; {args.steps} measured steps; {os.cpu_count()} cores), the mean of "
        f"{args.rounds} round(s) (seeds {s}-{s + args.rounds - 1})"
    )
    widths = [12, 22] + [8] * len(PARTS) + [8, 9, 9]
    print(fmt_row(["variant", "implementation", *PARTS, "queries", "kernels", "peak RSS"], widths))
    for r in rows:
        print(
            fmt_row(
                [
                    r["variant"],
                    r["impl"],
                    *(f"{r[p]:.2f}" for p in PARTS),
                    f"{r['queries']:.0f}",
                    f"{r['kernels'] / 1e3:.0f}k",
                    f"{r['peak_rss_mb']:.0f} MB",
                ],
                widths,
            )
        )
    print(
        "  fit = in-step fits (naive: sklearn's PCA and KDE; engine: prepare_window, the PCA refit from the"
        " window's sums, the window's codes, the GaussianKDE refit) + episode-end fit / 200 (the autoencoder's"
        " training; engine: the PCA window's sums, the lean autoencoder's window codes)"
    )
    print(
        "  density: engine GaussianKDE.near + log_density (prepared window, ordered per search), naive sklearn"
        " score_samples; kernels: query x point kernels computed per step"
    )
    print(
        "  engine rows: the search runs compiled with the encoding and the KDE (nan: not separable); the"
        " '(split)' row runs the same lean search from Python with each part timed (the same actions)"
    )
    print()
    print("ratio naive / fast")
    widths = [40, 10, 10, 22, 14, 10, 18]
    print(fmt_row(["", "decide", "total", "total, per round", "equal physics", "ceiling", "identical actions"], widths))
    for k, r in ratios.items():
        ident = "-" if r["identical_actions"] is None else ("yes" if r["identical_actions"] else "NO")
        print(
            fmt_row(
                [
                    k,
                    f"{r['decide']:.1f}x",
                    f"{r['total']:.1f}x",
                    " ".join(f"{x:.1f}x" for x in r["total_per_round"]),
                    f"{r['equal_physics']:.1f}x",
                    f"{r['ceiling']:.1f}x",
                    ident,
                ],
                widths,
            )
        )
    print(
        "  equal physics: the total ratio had the fast engine's trajectory cost the naive one's physics,"
        " naive total / (naive physics + fast fit + fast decide): where the actions differ (lean), so do the"
        " trajectories and their physics"
    )
    print("  ceiling: the total ratio at a decision of zero cost, naive total / (fast physics + fast fit)")
    print()
    print(f"ms per decision step vs the KDE window K (decide only; {args.sweep_steps} steps each)")
    widths = [12, 4, 7, 9, 9, 9, 10, 10]
    print(fmt_row(["variant", "K", "points", *IMPLS, "naive/cma", "naive/lean"], widths))
    for variant in ("pca", "autoencoder"):
        for k in (5, 10, 20, 40):
            d = {r["impl"]: r["decide"] for r in sweep if r["variant"] == variant and r["K"] == k}
            print(
                fmt_row(
                    [
                        variant,
                        k,
                        k * 200,
                        *(f"{d[i]:.2f}" for i in IMPLS),
                        *(f"{d['naive'] / d[i]:.1f}x" for i in ("fast-cma", "fast-lean")),
                    ],
                    widths,
                )
            )
    print()
    print(
        "autoencoder end-of-episode training (20 epochs, batch 256): naive (autograd, Adam.step) / engine, cma"
        " (torch's kernels by hand) / engine, lean (compiled)"
    )
    for r in training:
        print(
            f"  {r['pairs']:>6} pairs: {r['naive_train_s']:.2f} s / {r['train_s']:.2f} s / {r['lean_train_s']:.3f} s"
            f" ({r['naive_train_s'] / r['train_s']:.1f}x, {r['naive_train_s'] / r['lean_train_s']:.1f}x)"
        )
    print()
    print(
        "autoencoder: seconds per episode vs episode index e (M = 200 steps with a window of min(e, 20) "
        "episodes + physics + training on e x 200 pairs; train: naive / lean)"
    )
    widths = [6, 8, 13, 10, 10, 10]
    print(fmt_row(["e", "pairs", "train", *IMPLS], widths))
    for e_ in sorted({r["episode_index"] for r in per_episode}):
        d = {r["impl"]: r for r in per_episode if r["episode_index"] == e_}
        print(
            fmt_row(
                [
                    e_,
                    d["naive"]["pairs_trained"],
                    f"{d['naive']['train_s']:.2f} / {d['fast-lean']['train_s']:.2f}",
                    *(f"{d[i]['episode_s']:.2f}" for i in IMPLS),
                ],
                widths,
            )
        )
    elapsed = time.perf_counter() - started
    loads = [x for r in rows for x in r["load_average"]]
    print(
        f"\n(benchmark took {elapsed:.0f} s; 1-min load average during the main table "
        f"{min(loads):.2f}-{max(loads):.2f} on {os.cpu_count()} cores)"
    )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    for r in rows:
        r.pop("actions")
        for one in r["per_round"]:
            one.pop("actions")
    args.out.write_text(
        json.dumps(
            without_nan(
                {
                    "command": " ".join([Path(sys.executable).name, *sys.argv]),
                    "machine": {
                        "cpus": os.cpu_count(),
                        "platform": platform.platform(),
                        "python": platform.python_version(),
                    },
                    "settings": {
                        "steps": args.steps,
                        "sweep_steps": args.sweep_steps,
                        "warmup": args.warmup,
                        "seed": args.seed,
                        "rounds": args.rounds,
                        "history_from": args.history_from,
                        "histories": hp,
                        "history_episodes": args.history_episodes,
                        "training_sizes": args.training_sizes,
                        "episode_indices": args.episode_indices,
                    },
                    "steady_state_ms_per_step": rows,
                    "ratios": ratios,
                    "window_sweep": sweep,
                    "autoencoder_training": training,
                    "autoencoder_per_episode": per_episode,
                    "elapsed_s": elapsed,
                }
            ),
            indent=1,
            allow_nan=False,
        )
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
