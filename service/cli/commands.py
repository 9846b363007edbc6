"""The ``sanex`` command line: run one experiment locally, serve the API, run a worker,
submit to a running service, print reports."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, get_args

from pydantic import ValidationError

from storage.states import RunStatus

T = TypeVar("T")
USAGE_ERROR = 2  # argparse's own exit code for bad input
REPORT_FORMATS = {"markdown": "markdown", "md": "markdown", "json": "json", "html": "html"}  # sanex's -> the service's
URL_HELP = "the service (default $SANEX_URL, else http://127.0.0.1:8000; the token of $SANEX_TOKEN)"


def _fail(message: str) -> None:
    print(f"sanex: error: {message}", file=sys.stderr)
    raise SystemExit(USAGE_ERROR)


def _validation_message(error: ValidationError) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}" for e in error.errors())


def with_service(url: str | None, timeout: float | None, call: Callable[[Any], T]) -> T:
    """``call(client)`` with a ``service.client.http_client.Client`` of the service at ``url`` (default
    ``$SANEX_URL``; the token of ``$SANEX_TOKEN``): its 404 and 422 answers (bad input) exit 2
    with the service's message, anything else that fails exits 1."""
    import httpx

    from service.client.http_client import Client, ServiceError

    client = Client(url, timeout=timeout)
    try:
        with client:
            return call(client)
    except ServiceError as exc:
        if exc.status in (404, 422):
            _fail(str(exc))
        print(f"sanex: the service answered {exc.status}: {exc}", file=sys.stderr)
    except httpx.HTTPError as exc:
        print(f"sanex: cannot reach the service at {client.url}: {exc}", file=sys.stderr)
    raise SystemExit(1)


def load_config_file(path: str | None) -> dict:
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        _fail(f"--config {path}: {exc}")
    if not isinstance(data, dict):
        _fail(f"--config {path}: a JSON object of config fields is expected")
    return data


BOOLEANS = {"true": True, "false": False}


def _grid_value(field: str, text: str) -> Any:
    """One value of ``--grid FIELD=...``, read by the config field's type (int, float, bool, or a
    string for a choice); exits 2 naming ``grid.FIELD`` if it does not read as one."""
    from service.api.schemas import ExperimentSettings

    annotation = ExperimentSettings.model_fields[field].annotation
    text = text.strip()
    try:
        if annotation is bool:
            return BOOLEANS[text.lower()]
        if annotation is int:
            return int(text)
        if annotation is float:
            return float(text)
    except (KeyError, ValueError):
        kind = "true or false" if annotation is bool else f"a{'n' if annotation is int else ''} {annotation.__name__}"
        _fail(f"grid.{field}: {text!r} is not {kind}")
    if get_args(annotation) and all(isinstance(choice, str) for choice in get_args(annotation)):
        return text
    _fail(f"grid.{field}: a field of this type is swept through the API's JSON body, not --grid")


def parse_grid(items: list[str] | None) -> dict[str, list[Any]]:
    """``--grid FIELD=V1,V2,...`` (repeatable) as a grid, validated as the service would (exit 2
    naming ``grid.FIELD``: an unknown field, a value of the wrong type or out of range, a repeat)."""
    from service.api.schemas import GRID_FIELDS, Grid

    grid: dict[str, list[Any]] = {}
    for item in items or []:
        field, sep, values = item.partition("=")
        field = field.strip()
        if not sep:
            _fail(f"--grid {item}: FIELD=V1,V2,... is expected")
        if field not in GRID_FIELDS:
            _fail(f"grid.{field}: not a config field to sweep; fields: {', '.join(GRID_FIELDS)}")
        if field in grid:
            _fail(f"grid.{field}: given twice")
        grid[field] = [_grid_value(field, v) for v in values.split(",") if v.strip()]
    try:
        Grid.model_validate(grid)
    except ValidationError as exc:
        _fail("; ".join(f"grid.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()))
    return grid


def cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from engine.config import ExperimentConfig
    from engine.provenance import code_version, package_versions
    from engine.runner import JobSpec, run_job
    from engine.variants import VARIANTS
    from service.jobs.manager import finish_outcome
    from storage.catalog import Catalog, new_id

    if args.variant not in VARIANTS:
        _fail(f"variant: unknown variant {args.variant!r}; known: {', '.join(VARIANTS)}")
    overrides = load_config_file(args.config)
    try:  # the file is as strict as an HTTP body: "3" is no number, 1 no boolean
        ExperimentConfig.model_validate(overrides, strict=True)
    except ValidationError as exc:
        _fail(f"--config {args.config}: {_validation_message(exc)}")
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
        _fail(_validation_message(exc))
    catalog = Catalog(args.db)
    run_id = new_id("run")
    catalog.create_run(
        run_id,
        args.variant,
        config.seed,
        config.model_dump(mode="json"),
        config.config_hash(),
        config.episodes,
        code_version=code_version(),
        package_versions=package_versions(),
    )
    with tqdm(
        total=config.episodes, desc=f"{args.variant} seed {config.seed}", unit="episode", disable=args.quiet
    ) as bar:
        for result in run_job(JobSpec(run_id, args.variant, config)):
            catalog.store_episode(
                run_id,
                1,
                result.episode,
                result.pairs,
                result.control_steps,
                result.checkpoint,
                result.timings,
                result.train_losses,
            )
            bar.update(1)
    finish_outcome(catalog, run_id, 1)
    print(f"run {run_id}: {catalog.count_pairs(run_id)} pairs in {args.db}")
    catalog.close()
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from service.api.app import create_app
    from service.api.observability import configure_logging
    from service.api.security import is_loopback
    from service.api.settings import Settings

    overrides = {
        k: v
        for k, v in (
            ("host", args.host),
            ("port", args.port),
            ("data_dir", args.data_dir),
            ("workers", args.workers),
            ("executor", args.executor),
            ("ray_address", args.ray_address),
            ("duckdb_memory_limit", args.duckdb_memory_limit),
            ("log_format", args.log_format),
        )
        if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        _fail(_validation_message(exc))
    if settings.token is None and not is_loopback(settings.host):
        _fail(
            f"--host {settings.host} is beyond loopback: anyone who reaches the port could submit, delete and "
            f"post episodes. Set SANEX_TOKEN to a secret (every request then needs Authorization: Bearer <token>)"
        )
    log_config = configure_logging(settings.log_format)
    logging.getLogger("sanex.serve").info(
        "serving on http://%s:%s (docs at /docs), %s %s workers, catalog %s",
        settings.host,
        settings.port,
        settings.workers,
        settings.executor,
        settings.database,
    )
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_config=log_config)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    import logging
    import signal

    from workers.remote import RemoteWorker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from service.client.http_client import auth_headers, service_url

    url = service_url(args.url)
    worker = RemoteWorker(url, args.name, headers=auth_headers())
    signal.signal(signal.SIGTERM, lambda *_: worker.stop())
    print(f"sanex worker {worker.name}: taking jobs from {url}", flush=True)
    worker.serve_forever(max_jobs=args.max_jobs)
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    from service.client.http_client import follow, submit
    from service.client.presets import PRESETS

    body = json.loads(json.dumps(PRESETS[args.preset])) if args.preset else {"variants": [], "seeds": [], "config": {}}
    if args.variants:
        body["variants"] = [v.strip() for v in args.variants.split(",") if v.strip()]
    if args.seeds:
        try:
            body["seeds"] = [int(s) for s in args.seeds.split(",") if s.strip()]
        except ValueError:
            _fail(f"--seeds: a comma-separated list of integers is expected, got {args.seeds!r}")
    body["config"] = {**body.get("config", {}), **load_config_file(args.config)}
    grid = parse_grid(args.grid)
    if grid:
        body["grid"] = {**body.get("grid", {}), **grid}
    if args.grid_mode:
        body["grid_mode"] = args.grid_mode
    if args.search:
        body["config"]["search"] = args.search
    if args.name:
        body["name"] = args.name
    if not body["variants"] or not body["seeds"]:
        _fail("variants and seeds: give --preset, or --variants and --seeds")
    body["force"] = args.force

    def submit_and_follow(client):
        experiment, created = submit(client.http, body)
        print(
            f"experiment {experiment['id']} ({'submitted' if created else 'already submitted'}): "
            f"{len(experiment['runs'])} runs",
            flush=True,
        )
        url = client.url
        return url, None if args.no_wait else follow(client.http, experiment["id"], show_progress=not args.quiet)

    url, experiment = with_service(args.url, 30.0, submit_and_follow)
    if experiment is None:
        return 0
    print(f"experiment {experiment['id']}: {experiment['status']}")
    for run in experiment["runs"]:
        if run["error"]:
            print(f"  {run['variant']} seed {run['seed']}: {run['error'].strip().splitlines()[-1]}")
    print(
        f"  status: {url}/experiments/{experiment['id']}\n"
        f"  pairs:  {url}/runs/<run id>/pairs?format=csv"
        f"   (run ids: {url}/runs?experiment_id={experiment['id']})\n"
        f"  docs:   {url}/docs"
    )
    return 0 if experiment["status"] == RunStatus.SUCCEEDED else 1


def cmd_report(args: argparse.Namespace) -> int:
    """The experiment's report from the service, printed or written to ``-o`` (replaced if it
    exists, as ``sanex pairs`` and ``record`` do); the HTML is one self-contained file."""
    checkpoints = None
    if args.checkpoints:
        try:
            checkpoints = [int(c) for c in args.checkpoints.split(",") if c.strip()]
        except ValueError:
            _fail(f"--checkpoints: a comma-separated list of integers is expected, got {args.checkpoints!r}")
    out = None if args.output is None else Path(args.output)
    if out is not None and (out.is_dir() or not out.parent.is_dir()):
        _fail(f"-o {out}: not a file in an existing directory")
    figures = None if args.figures is None else Path(args.figures)
    if figures is not None and figures.exists() and not figures.is_dir():
        _fail(f"--figures {figures}: not a directory")
    fmt = REPORT_FORMATS[args.format]

    def fetch(client: Any) -> Any:
        body = client.report(args.experiment_id, checkpoints, fmt)
        if figures is not None:  # the report is stored now: its figures come from the same evaluation
            from service.artifacts.plots import FIGURE_FORMATS, figure_names

            figures.mkdir(parents=True, exist_ok=True)
            grid = "sweep" in client.report(args.experiment_id, checkpoints, "json")
            for name in figure_names(grid):
                for ext in FIGURE_FORMATS:
                    client.figure(args.experiment_id, name, ext, figures / f"{name}.{ext}", checkpoints)
            print(f"wrote {len(figure_names(grid)) * len(FIGURE_FORMATS)} figures into {figures}", file=sys.stderr)
        return body

    body = with_service(args.url, None, fetch)
    text = json.dumps(body, indent=2) + "\n" if fmt == "json" else body
    if out is None:
        print(text, end="" if text.endswith("\n") else "\n")
        return 0
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        _fail(f"-o {out}: {exc}")
    print(f"wrote {out} ({len(text.encode()) / 1e3:.0f} kB)")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    """The same .rrd as GET /runs/{id}/recording.rrd: from a running service, or (``--db``)
    straight from a DuckDB file that no service holds (one written by ``sanex run``)."""
    out = Path(args.output or f"{args.run_id}.rrd")
    if args.db:
        from service.artifacts.visualise import run_rrd
        from storage.catalog import Catalog

        if not Path(args.db).exists():
            _fail(f"--db: no such file {args.db}")
        catalog = Catalog(args.db, read_only=True)
        run = catalog.get_run(args.run_id)
        if run is None or run.episodes_done == 0:
            _fail(
                f"run_id: {args.run_id} is not in {args.db}"
                if run is None
                else f"run_id: {args.run_id} has no episode yet"
            )
        with out.open("wb") as f:
            for piece in run_rrd(catalog, run, args.control_stride):
                f.write(piece)
    else:
        with_service(args.url, None, lambda client: client.recording(args.run_id, out, args.control_stride))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): open it with `rerun {out}`")
    return 0


def cmd_ls(args: argparse.Namespace) -> int:
    """The experiments, newest first: id, status, progress, variants x seeds, name."""
    filters = {"status": args.status, "name": args.name, "limit": args.limit}
    experiments = with_service(args.url, 30.0, lambda client: client.experiments(**filters))
    for e in experiments:
        runs = e["runs"]
        done, total = sum(r["episodes_done"] for r in runs), sum(r["episodes_total"] for r in runs)
        variants, seeds = sorted({r["variant"] for r in runs}), sorted({r["seed"] for r in runs})
        print(
            f"{e['id']}  {e['status']:<9}  {done:>6}/{total:<6} episodes  "
            f"{len(variants)} variants x {len(seeds)} seeds  {e.get('name') or ''}"
        )
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    """An experiment's or a run's status as JSON."""
    print(json.dumps(with_service(args.url, 30.0, lambda client: client.status(args.id)), indent=2))
    return 0


def cmd_cancel(args: argparse.Namespace) -> int:
    print(json.dumps(with_service(args.url, 30.0, lambda client: client.cancel(args.id)), indent=2))
    return 0


def cmd_rm(args: argparse.Namespace) -> int:
    with_service(args.url, 30.0, lambda client: client.delete(args.experiment_id))
    print(f"deleted {args.experiment_id}")
    return 0


def cmd_pairs(args: argparse.Namespace) -> int:
    import pyarrow.parquet as pq

    out = Path(args.output)
    table = with_service(args.url, None, lambda client: client.pairs(args.run_id, args.episode_from, args.episode_to))
    pq.write_table(table, out)
    print(f"wrote {out}: {table.num_rows} pairs")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """One dataset per run (of a run id, or each run of an experiment id with a stored episode)
    under DIR, in the layout of service/artifacts/datasets.py: from a running service, or (``--db``) straight
    from a DuckDB file no service holds. Everything is written to a temporary directory first and
    moved into DIR at the end, so a refusal writes nothing."""
    import shutil
    import tempfile

    from service.artifacts.datasets import FORMATS

    if args.format not in FORMATS:
        _fail(f"--format: {args.format!r} is not one of {', '.join(FORMATS)}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        _fail(f"--output: {out} is not a directory")
    if out.exists() and any(out.iterdir()) and not args.force:
        _fail(f"--output: {out} exists and is not empty (--force writes into it, replacing these runs' datasets)")
    staging = Path(tempfile.mkdtemp(prefix="sanex-export-"))
    try:
        written = _export_db(args, staging) if args.db else _export_service(args, staging)
        for relative in written:
            target = out / relative
            if target.exists():
                shutil.rmtree(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(staging / relative, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    for relative in written:
        print(f"wrote {out / relative}")
    return 0


def _stored(some_id: str, runs: list[tuple[str, int]]) -> list[str]:
    """The ids of ``runs`` ((id, episodes stored)) with a stored episode; none is an error (exit 1)."""
    stored = [run_id for run_id, done in runs if done]
    for run_id, done in runs:
        if not done:
            print(f"sanex: {run_id} has no stored episode yet: left out", file=sys.stderr)
    if not stored:
        print(f"sanex: nothing to export: {some_id} has no stored episode yet", file=sys.stderr)
        raise SystemExit(1)
    return stored


def _export_service(args: argparse.Namespace, staging: Path) -> list[Path]:
    import zipfile

    from service.artifacts.datasets import dataset_path

    def fetch(client) -> list[Path]:
        found = client.status(args.id)
        runs = found["runs"] if "runs" in found else [found]
        written = []
        for run_id in _stored(args.id, [(r["id"], r["episodes_done"]) for r in runs]):
            archive = client.dataset(run_id, args.format, staging / f"{run_id}.zip")
            with zipfile.ZipFile(archive) as zipped:
                zipped.extractall(staging)
            archive.unlink()
            written.append(dataset_path(run_id, args.format))
        return written

    return with_service(args.url, None, fetch)


def _export_db(args: argparse.Namespace, staging: Path) -> list[Path]:
    from service.artifacts.datasets import dataset_path, write
    from storage.catalog import Catalog

    if not Path(args.db).exists():
        _fail(f"--db: no such file {args.db}")
    catalog = Catalog(args.db, read_only=True)
    try:
        if args.id.startswith("run_"):
            run = catalog.get_run(args.id)
            runs = [run] if run is not None else []
        else:
            runs = catalog.list_runs(args.id) if catalog.get_experiment(args.id) is not None else []
        if not runs:
            _fail(f"id: no run or experiment {args.id!r} in {args.db}")
        by_id = {r.id: r for r in runs}
        stored = _stored(args.id, [(r.id, r.episodes_done) for r in runs])
        for run_id in stored:
            write(catalog, by_id[run_id], args.format, staging)
        return [dataset_path(run_id, args.format) for run_id in stored]
    finally:
        catalog.close()


SEARCH_HELP = "the action search: lean (default), a compiled CMA-ES with pycma's constants; or cma, pycma itself"


def search_choices() -> tuple[str, ...]:
    """The config's ``search`` values (engine.config), for --search."""
    from engine.config import ExperimentConfig

    return get_args(ExperimentConfig.model_fields["search"].annotation)


def grid_mode_choices() -> tuple[str, ...]:
    from engine.grid import GridMode

    return tuple(GridMode)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sanex", description=__doc__)
    parser.add_argument("--version", action=VersionAction, nargs=0, help="print sanex's version and exit")
    sub = parser.add_subparsers(dest="command", required=True)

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

    serve = sub.add_parser("serve", help="start the API with embedded workers and a local DuckDB file")
    serve.add_argument("--host", help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, help="port (default 8000)")
    serve.add_argument("--data-dir", help="where the DuckDB file lives (default ./data)")
    serve.add_argument("--workers", type=int, help="embedded worker processes (default: one per core)")
    serve.add_argument("--executor", help="local (default) or ray")
    serve.add_argument("--ray-address", help="the Ray cluster to run jobs on, with --executor ray")
    serve.add_argument("--duckdb-memory-limit", help="cap on DuckDB's buffer pool, e.g. 1GiB (default 512MiB)")
    serve.add_argument("--log-format", choices=["text", "json"], help="json: one JSON object per log line")
    serve.set_defaults(func=cmd_serve)

    worker = sub.add_parser("worker", help="a standalone worker taking jobs from a running service over HTTP")
    worker.add_argument("--url", help=URL_HELP)
    worker.add_argument("--name", help="how the worker shows in runs (default host:pid)")
    worker.add_argument("--max-jobs", type=int, help="exit after this many jobs (default: run until stopped)")
    worker.set_defaults(func=cmd_worker)

    submit = sub.add_parser("submit", help="submit an experiment to a running service and follow its progress")
    submit.add_argument(
        "--preset",
        choices=["thesis", "quick", "demo", "ablation"],
        help="a whole protocol (see service/client/presets.py)",
    )
    submit.add_argument("--variants", help="comma-separated: baseline,pca,autoencoder,uniform,max_speed,pink,ou")
    submit.add_argument("--seeds", help="comma-separated integers")
    submit.add_argument("--config", help="a JSON file of config overrides")
    submit.add_argument(
        "--grid",
        action="append",
        metavar="FIELD=V1,V2,...",
        help="sweep a config field over these values (repeatable): one run per variant x seed x grid point",
    )
    submit.add_argument("--grid-mode", choices=grid_mode_choices(), help="product (default) or one_at_a_time")
    submit.add_argument("--search", choices=search_choices(), help=SEARCH_HELP)
    submit.add_argument("--name", help="the experiment's name")
    submit.add_argument("--force", action="store_true", help="a new experiment even if the same one exists")
    submit.add_argument("--url", help=URL_HELP)
    submit.add_argument("--no-wait", action="store_true", help="return once submitted")
    submit.add_argument("--quiet", action="store_true", help="no progress bars")
    submit.set_defaults(func=cmd_submit)

    report = sub.add_parser("report", help="print or write an experiment's report from a running service")
    report.add_argument("experiment_id")
    report.add_argument(
        "--checkpoints", help="comma-separated episode counts (default: quarters of the stored episodes)"
    )
    report.add_argument(
        "--format",
        choices=list(REPORT_FORMATS),
        default="markdown",
        help="markdown (or md, the default), json, or html: one self-contained page, figures inline",
    )
    report.add_argument("-o", "--output", help="the file to write, replaced if it exists (default: print it)")
    report.add_argument("--figures", metavar="DIR", help="also write every figure into DIR, as NAME.png and NAME.svg")
    report.add_argument("--url", help=URL_HELP)
    report.set_defaults(func=cmd_report)

    record = sub.add_parser("record", help="write a run's Rerun recording (.rrd)")
    record.add_argument("run_id")
    record.add_argument("-o", "--output", help="the .rrd file to write (default RUN_ID.rrd)")
    record.add_argument("--url", help=URL_HELP)
    record.add_argument("--db", help="read a DuckDB file directly instead (no service may hold it)")
    record.add_argument("--control-stride", type=int, default=1, help="keep every n-th control step")
    record.set_defaults(func=cmd_record)

    ls = sub.add_parser("ls", help="list a service's experiments, newest first")
    ls.add_argument("--status", help="only experiments with this status")
    ls.add_argument("--name", help="only experiments whose name contains this")
    ls.add_argument("--limit", type=int, help="at most this many")
    ls.add_argument("--url", help=URL_HELP)
    ls.set_defaults(func=cmd_ls)

    status = sub.add_parser("status", help="an experiment's or a run's status (JSON)")
    status.add_argument("id", help="an experiment id, or a run id (run_...)")
    status.add_argument("--url", help=URL_HELP)
    status.set_defaults(func=cmd_status)

    cancel = sub.add_parser("cancel", help="cancel an experiment's queued and running runs, or one run")
    cancel.add_argument("id", help="an experiment id, or a run id (run_...)")
    cancel.add_argument("--url", help=URL_HELP)
    cancel.set_defaults(func=cmd_cancel)

    rm = sub.add_parser("rm", help="delete an experiment that has ended, with everything its runs stored")
    rm.add_argument("experiment_id")
    rm.add_argument("--url", help=URL_HELP)
    rm.set_defaults(func=cmd_rm)

    pairs = sub.add_parser("pairs", help="write a run's pairs to a Parquet file")
    pairs.add_argument("run_id")
    pairs.add_argument("-o", "--output", required=True, help="the .parquet file to write")
    pairs.add_argument("--episode-from", type=int, help="the first episode (default 0)")
    pairs.add_argument("--episode-to", type=int, help="the last episode (default the last stored)")
    pairs.add_argument("--url", help=URL_HELP)
    pairs.set_defaults(func=cmd_pairs)

    export = sub.add_parser("export", help="write the datasets of a run or of an experiment's runs (Minari, HF)")
    export.add_argument("id", help="a run id (run_...), or an experiment id: one dataset per run")
    export.add_argument("--format", required=True, help="minari or hf (Hugging Face)")
    export.add_argument("-o", "--output", required=True, help="the directory to write them under")
    export.add_argument("--force", action="store_true", help="write into a directory that is not empty")
    export.add_argument("--url", help=URL_HELP)
    export.add_argument("--db", help="read a DuckDB file directly instead (no service may hold it)")
    export.set_defaults(func=cmd_export)
    return parser


class VersionAction(argparse.Action):
    """``--version``, asking git for the code's version only when given (argparse's own version
    action needs the string when the parser is built, i.e. on every command)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"sanex {version()}")
        parser.exit()


def version() -> str:
    """The installed distribution's version and the code's (git) version."""
    from importlib.metadata import version as installed

    from engine.provenance import code_version

    return f"{installed('sanex')} ({code_version()})"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
