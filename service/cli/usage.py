"""What the groups of commands share: the usage error, a config file, the help of shared flags."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import get_args

from pydantic import ValidationError

USAGE_ERROR = 2  # argparse's own exit code for bad input
URL_HELP = "the service (default $SANEX_URL, else http://127.0.0.1:8000; the token of $SANEX_TOKEN)"
SEARCH_HELP = "the action search: lean (default), a compiled CMA-ES with pycma's constants; or cma, pycma itself"


def fail(message: str) -> None:
    print(f"sanex: error: {message}", file=sys.stderr)
    raise SystemExit(USAGE_ERROR)


def validation_message(error: ValidationError) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'config'}: {e['msg']}" for e in error.errors())


def load_config_file(path: str | None) -> dict:
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        fail(f"--config {path}: {exc}")
    if not isinstance(data, dict):
        fail(f"--config {path}: a JSON object of config fields is expected")
    return data


def search_choices() -> tuple[str, ...]:
    """The config's ``search`` values (engine.config), for --search."""
    from engine.config import ExperimentConfig

    return get_args(ExperimentConfig.model_fields["search"].annotation)
