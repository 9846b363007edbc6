"""``sanex run``: one run in this process, without the service, into a DuckDB file of its own.

The run goes through the job manager's own ``execute``, as a service's slot runs a claimed one:
the same storing of each episode and the same end of the attempt, computed in this thread.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from pydantic import ValidationError

from service.cli.usage import SEARCH_HELP, fail, load_config_file, search_choices, validation_message

if TYPE_CHECKING:
    import pyarrow as pa
    from tqdm import tqdm

WORKER = "cli"  # who runs a run of `sanex run`, as the run shows it
LEASE_SECONDS = 600.0  # each stored episode's lease: no other process takes the file's run, none reaps it


class _Progress:
    """The progress bar, as a listener of the job manager: one step per stored episode."""

    def __init__(self, bar: tqdm) -> None:
        self.bar = bar

    def episode_stored(self, run_id: str, pairs: pa.Table, control_steps: pa.Table) -> None:
        self.bar.update(1)

    def run_ended(self, run_id: str) -> None:
        pass


def cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from engine.config import ExperimentConfig
    from engine.provenance import code_version, package_versions
    from engine.variants import VARIANTS
    from service.jobs.manager import JobManager
    from storage.catalog import Catalog, new_id
    from storage.states import RunStatus
    from workers.executors import InProcessExecutor

    if args.variant not in VARIANTS:
        fail(f"variant: unknown variant {args.variant!r}; known: {', '.join(VARIANTS)}")
    overrides = load_config_file(args.config)
    try:  # the file is as strict as an HTTP body: "3" is no number, 1 no boolean
        ExperimentConfig.model_validate(overrides, strict=True)
    except ValidationError as exc:
        fail(f"--config {args.config}: {validation_message(exc)}")
    for field, value in (
        ("episodes", args.episodes),
        ("steps_per_episode", args.steps),
        ("seed", args.seed),
        ("search", args.search),
    ):
        if value is not None:
            overrides[field] = value
    try:
        config = ExperimentConfig(**overrides)
    except ValidationError as exc:
        fail(validation_message(exc))
    catalog = Catalog(args.db)
    run_id = new_id("run")
    claim = catalog.create_run(
        run_id,
        args.variant,
        config.seed,
        config.model_dump(mode="json"),
        config.config_hash(),
        config.episodes,
        worker=WORKER,
        code_version=code_version(),
        package_versions=package_versions(),
    )
    with tqdm(
        total=config.episodes, desc=f"{args.variant} seed {config.seed}", unit="episode", disable=args.quiet
    ) as bar:
        JobManager(catalog, InProcessExecutor(WORKER), LEASE_SECONDS, listeners=[_Progress(bar)]).execute(claim)
    run = catalog.get_run(run_id)
    failed = run.status == RunStatus.FAILED  # the job raised: the run's error ends with its traceback
    if failed:
        print(f"sanex: run {run_id} failed: {run.error}", file=sys.stderr)
    else:
        print(f"run {run_id}: {catalog.count_pairs(run_id)} pairs in {args.db}")
    catalog.close()
    return 1 if failed else 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser("run", help="run one experiment in this process, without the service")
    run.add_argument("--variant", required=True, help="baseline, pca, autoencoder, uniform, max_speed, pink or ou")
    run.add_argument("--episodes", type=int, help="N (default 200)")
    run.add_argument("--steps", type=int, help="M decision steps per episode (default 200)")
    run.add_argument("--seed", type=int, help="the run's seed (default 0)")
    run.add_argument("--config", help="a JSON file of config fields")
    run.add_argument("--search", choices=search_choices(), help=SEARCH_HELP)
    run.add_argument("--db", default="runs.duckdb", help="the DuckDB file to write (default runs.duckdb)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=cmd_run)
