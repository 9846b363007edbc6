"""The API's bodies, as pydantic models (the contract outside clients rely on)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic.json_schema import SkipJsonSchema

from engine.config import ExperimentConfig, Seed
from engine.variants import VARIANTS, Variant
from storage.states import RunStatus
from workers.protocol import Error


class ExperimentSettings(ExperimentConfig):
    """The experiment config without its seed: each run's seed comes from ``seeds``."""

    seed: SkipJsonSchema[None] = Field(None, exclude=True)  # type: ignore[assignment]


class ExperimentCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Annotated[str | None, Field(max_length=200)] = None
    variants: Annotated[
        list[Variant], Field(min_length=1, max_length=len(VARIANTS), json_schema_extra={"uniqueItems": True})
    ]
    seeds: Annotated[list[Seed], Field(min_length=1, max_length=1000, json_schema_extra={"uniqueItems": True})]
    config: ExperimentSettings = Field(
        default_factory=ExperimentSettings,
        description="Overrides of the experiment config; the seed comes from `seeds`.",
    )
    force: bool = Field(False, description="Create a new experiment even if the same specification exists.")

    @field_validator("variants", "seeds")
    @classmethod
    def _unique(cls, values: list) -> list:
        if len(set(values)) != len(values):
            raise ValueError("values must be unique")
        return values

    def run_configs(self) -> list[tuple[str, ExperimentConfig]]:
        """One config per (variant, seed), in submission order."""
        base = self.config.model_dump(exclude={"seed"})
        return [(v, ExperimentConfig(**base, seed=s)) for v in self.variants for s in self.seeds]


class Attempt(BaseModel):
    attempt: int
    worker: str | None
    first_episode: int
    started_at: dt.datetime
    finished_at: dt.datetime | None
    outcome: str | None
    error: str | None


class EpisodeInfo(BaseModel):
    episode: int
    attempt: int = Field(description="the attempt that stored it")
    stored_at: dt.datetime
    seconds: float
    physics_s: float
    decide_s: float
    fit_s: float
    train_losses: list[float] = Field(description="the autoencoder's mean loss per epoch after this episode")
    peak_rss_mb: float | None = Field(
        description="peak resident memory of the worker process that ran it, up to its end (MiB)"
    )


class Run(BaseModel):
    id: str
    experiment_id: str | None
    variant: str
    seed: int
    status: RunStatus
    episodes_done: int
    episodes_total: int
    progress: float = Field(description="episodes_done / episodes_total")
    partial: bool = Field(description="ended (cancelled) with fewer episodes than asked for")
    cancel_requested: bool
    attempts: int
    max_attempts: int
    error: str | None
    worker: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    updated_at: dt.datetime
    duration_s: float | None = Field(description="from first start to finish (or to now while running)")
    config: dict[str, Any]
    config_hash: str
    code_version: str
    package_versions: dict[str, str]


class RunDetail(Run):
    attempt_history: list[Attempt]
    timings: dict[str, float] = Field(
        description="seconds over the stored episodes: physics, decide (search), fit, total"
    )
    peak_rss_mb: float | None = Field(
        description="the largest peak resident memory of a worker process over the "
        "stored episodes (MiB); null before the first"
    )


class Experiment(BaseModel):
    id: str
    name: str | None
    status: RunStatus = Field(
        description="running while any run is queued or running; else failed, cancelled or succeeded"
    )
    created_at: dt.datetime
    variants: list[str]
    seeds: list[int]
    config: dict[str, Any]
    episodes_done: int
    episodes_total: int
    runs: list[Run]


class CancelResult(BaseModel):
    cancelled: list[str] = Field(description="runs cancelled at once (they were queued)")
    stopping: list[str] = Field(description="running runs that stop after their current episode")


class Worker(BaseModel):
    name: str
    pid: int | None
    alive: bool
    run_id: str | None


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    executor: str
    workers: list[Worker]
    runs: dict[str, int]
    duckdb_memory_limit: str = Field(description="the catalog's DuckDB buffer-pool cap (SANEX_DUCKDB_MEMORY_LIMIT)")


class ValidationErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    detail: list[ValidationErrorItem]


NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Error, "description": "No such id", "content": {"application/json": {}}}
}
INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorBody, "description": "Invalid input; `loc` names the field"}
}
# The same, for routes whose success is not JSON (server-sent events): their 422 still is.
INVALID_JSON: dict[int | str, dict[str, Any]] = {422: {**INVALID[422], "content": {"application/json": {}}}}
