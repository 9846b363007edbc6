"""The API's bodies, as pydantic models (the contract outside clients rely on)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from pydantic.json_schema import SkipJsonSchema

from engine.config import ExperimentConfig, Seed
from engine.variants import VARIANTS, Variant
from storage.states import RunStatus
from workers.protocol import Error

# An experiment's labels (PATCH /experiments/{id}): at most MAX_TAGS distinct tags of 1..TAG_CHARS
# characters, and notes of at most NOTES_CHARS.
MAX_TAGS = 20
TAG_CHARS = 40
NOTES_CHARS = 10_000
Tag = Annotated[str, Field(min_length=1, max_length=TAG_CHARS)]


def _distinct(values: list) -> list:
    if len(set(values)) != len(values):
        raise ValueError("values must be unique")
    return values


def distinct_list(item: Any, min_length: int, max_length: int) -> Any:
    """A list of ``item`` without repeats, of ``min_length``..``max_length`` items (and a schema that says so)."""
    return Annotated[
        list[item],
        Field(min_length=min_length, max_length=max_length, json_schema_extra={"uniqueItems": True}),
        AfterValidator(_distinct),
    ]


class ExperimentSettings(ExperimentConfig):
    """The experiment config without its seed: each run's seed comes from ``seeds``.

    Strict, as every request body: a string is never a number, a number never a boolean. What
    JSON cannot say otherwise is taken as JSON says it: an array for the joint positions' tuple
    (engine.config.JointPositions)."""

    model_config = ConfigDict(strict=True)

    seed: SkipJsonSchema[None] = Field(None, exclude=True)  # type: ignore[assignment]


class ExperimentCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    name: Annotated[str | None, Field(max_length=200)] = None
    variants: distinct_list(Variant, 1, len(VARIANTS))
    seeds: distinct_list(Seed, 1, 1000)
    config: ExperimentSettings = Field(
        default_factory=ExperimentSettings,
        description="Overrides of the experiment config; the seed comes from `seeds`.",
    )
    force: bool = Field(False, description="Create a new experiment even if the same specification exists.")

    def run_configs(self) -> list[tuple[str, ExperimentConfig]]:
        """One config per (variant, seed), in submission order."""
        base = self.config.model_dump(exclude={"seed"})
        return [(v, ExperimentConfig(**base, seed=s)) for v in self.variants for s in self.seeds]


class ExperimentPatch(BaseModel):
    """What ``PATCH /experiments/{id}`` sets; a field left out is left as it is."""

    model_config = ConfigDict(extra="forbid", strict=True)

    tags: distinct_list(Tag, 0, MAX_TAGS) = Field(
        [], description=f"replaces the old tags: at most {MAX_TAGS} distinct ones, of 1-{TAG_CHARS} characters"
    )
    notes: Annotated[str, Field(max_length=NOTES_CHARS)] = Field(
        "", description=f"free text, at most {NOTES_CHARS} characters"
    )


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
    tags: list[str] = Field(description="set by PATCH /experiments/{id}")
    notes: str = Field(description="set by PATCH /experiments/{id}")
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


TOTAL_COUNT = "X-Total-Count"
PAGE: dict[int | str, dict[str, Any]] = {
    200: {
        "description": f"One page; the `{TOTAL_COUNT}` header counts every match over all pages",
        "headers": {
            TOTAL_COUNT: {"description": "matches over all pages", "schema": {"type": "integer", "minimum": 0}}
        },
    }
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Error, "description": "No such id", "content": {"application/json": {}}}
}
STATE_CONFLICT: dict[int | str, dict[str, Any]] = {
    409: {"model": Error, "description": "Not in a state that allows it; the detail says which"}
}
INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorBody, "description": "Invalid input; `loc` names the field"}
}
# The same, for routes whose success is not JSON (server-sent events): their 422 still is.
INVALID_JSON: dict[int | str, dict[str, Any]] = {422: {**INVALID[422], "content": {"application/json": {}}}}
