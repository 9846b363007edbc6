"""Service settings (pydantic-settings): CLI flags override ``SANEX_*`` environment variables."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.jobs.scheduling import Evaluate

_UNITS = {
    "B": 1,
    "KB": 10**3,
    "MB": 10**6,
    "GB": 10**9,
    "TB": 10**12,
    "KiB": 2**10,
    "MiB": 2**20,
    "GiB": 2**30,
    "TiB": 2**40,
}
_SIZE = re.compile(r"^([0-9]+(?:\.[0-9]+)?)\s*(" + "|".join(_UNITS) + r")$")  # a size as DuckDB reads it
# A floor, not DuckDB's own minimum (10,000 B fails on connecting): a cap far below the working
# memory of an episode's bulk insert only trades speed for out-of-memory errors. The tests run
# an experiment at this floor.
MIN_DUCKDB_MEMORY = 64 * 2**20
# The default cap: DuckDB's own default (80 % of the RAM) lets the one writer's process grow over a
# protocol's file far beyond what serving it needs. DuckDB keeps what it read up to its cap, on
# top of the process's own few hundred MiB (its imports, a recording's working memory): the cap
# keeps the whole within 1.5 GiB while a protocol's recording is served (docs/design.md).
DEFAULT_DUCKDB_MEMORY = "512MiB"
# An episode's upload from a standalone worker is the largest legitimate body: the thesis' 200
# decision steps x 20 control steps take about 1 MB as base64 Arrow (docs/design.md); the cap
# leaves room for episodes some 60 times that, and refuses what no episode needs.
DEFAULT_MAX_BODY_BYTES = 64 * 2**20
MIN_TOKEN_CHARS = 16  # a shorter secret is guessable over the network


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SANEX_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("data")
    workers: int = Field(
        default_factory=lambda: os.cpu_count() or 1,
        ge=0,
        description="embedded worker processes (0: only standalone `sanex worker`s run jobs)",
    )
    executor: Literal["local", "ray"] = "local"
    log_format: Literal["text", "json"] = Field("text", description="json: one JSON object per log line")
    ray_address: str | None = None
    max_attempts: int = Field(3, ge=1, description="failed or lost attempts before a run is failed")
    evaluate: Evaluate = Field(
        Evaluate.ON_END,
        description="on_end: each experiment's evaluation computed as its runs go and end; "
        "on_request: only once a report or figure of it is asked for (many small experiments nobody reads)",
    )
    lease_seconds: float = Field(120.0, gt=0, description="a worker that stays silent this long has lost its job")
    max_decision_steps: int = Field(
        2_000_000, ge=1, description="cap on variants x seeds x episodes x steps of one experiment"
    )
    token: SecretStr | None = Field(
        None,
        description="the bearer token every route but /health then needs; required to bind beyond loopback",
    )
    max_body_bytes: int = Field(
        DEFAULT_MAX_BODY_BYTES, ge=1024, description="a request body above this many bytes is refused (413)"
    )
    duckdb_memory_limit: str | None = Field(
        DEFAULT_DUCKDB_MEMORY,
        description="cap on DuckDB's buffer pool for the catalog, e.g. '2GiB'; null: DuckDB's own, 80 % of the RAM",
    )

    @field_validator("duckdb_memory_limit")
    @classmethod
    def _a_size_duckdb_can_run_in(cls, value: str | None) -> str | None:
        if value is None:
            return None
        match = _SIZE.match(value.strip())
        if match is None:
            raise ValueError(f"a size such as 512MiB or 2GB (units {', '.join(_UNITS)}), not {value!r}")
        if float(match[1]) * _UNITS[match[2]] < MIN_DUCKDB_MEMORY:
            raise ValueError(f"at least 64MiB (the catalog's bulk inserts need working memory), not {value}")
        return value.strip()

    @field_validator("token")
    @classmethod
    def _a_token_worth_the_name(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None and len(value.get_secret_value().strip()) < MIN_TOKEN_CHARS:
            raise ValueError(
                f"at least {MIN_TOKEN_CHARS} characters (e.g. python -c 'import secrets; print(secrets.token_hex(32))')"
            )
        return value

    @property
    def database(self) -> Path:
        return self.data_dir / "sanex.duckdb"
