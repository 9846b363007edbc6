"""The standalone worker's protocol: the wire models of ``/worker/...`` and their codec.

Both ends import this one module: the service's worker routes (service/api/routers/workers.py)
validate requests and answer with these models; ``sanex worker`` (workers/remote.py) sends them
(``model_dump(mode="json")``) and reads the answers. The exchange of one job:

1. ``POST /worker/claim`` (``ClaimRequest``): 200 ``Assignment``, or 204 when nothing is queued.
   A resuming worker fetches the pairs stored before ``next_episode`` as Parquet from
   ``GET /runs/{id}/pairs`` and restores the strategy from the assignment's checkpoint.
2. Per episode ``POST /worker/runs/{id}/episodes`` (``EpisodeUpload``), and meanwhile
   ``POST /worker/runs/{id}/heartbeat`` (``HeartbeatRequest``) to renew the lease while it
   computes: both answer ``GoOn``.
3. ``POST /worker/runs/{id}/finish`` (``FinishRequest``).

An attempt that is not (or no longer) the running one is answered 409 with an ``Error``.
Tables travel inside the JSON as base64 Arrow IPC streams, the checkpoint as base64 bytes.
"""

from __future__ import annotations

import base64
import io
from typing import Annotated, Any, Literal

import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field

from engine.config import Integral
from engine.records import EpisodeResult

# Its numbers are JSON numbers, never booleans: pydantic's lax mode would take true for 1. The
# requests are strict throughout (REQUEST), as every request body of the service.
AttemptNumber = Annotated[int, Field(ge=1, le=2**31 - 1, strict=True), Integral]
EpisodeNumber = Annotated[int, Field(ge=0, le=2**31 - 1, strict=True), Integral]
Number = Annotated[float, Field(strict=True)]
REQUEST = ConfigDict(extra="forbid", strict=True)
ERROR_CHARS = 20_000  # the longest error a worker reports (the tail of its traceback)


class ClaimRequest(BaseModel):
    model_config = REQUEST
    worker: Annotated[str, Field(min_length=1, max_length=200)]


class Assignment(BaseModel):
    run_id: str
    attempt: int
    variant: str
    config: dict[str, Any]
    next_episode: int = Field(description="resume here; fetch the stored pairs of episodes before it")
    checkpoint: str | None = Field(description="base64 of the checkpoint stored with the last episode")
    lease_seconds: float


class EpisodeUpload(BaseModel):
    model_config = REQUEST
    attempt: AttemptNumber
    episode: EpisodeNumber
    pairs: str = Field(description="base64 of an Arrow IPC stream of the episode's pairs")
    control_steps: str = Field(description="base64 of an Arrow IPC stream of its control steps")
    checkpoint: str = Field(description="base64 of the strategy checkpoint after the episode")
    timings: dict[str, Number] = Field(default_factory=dict)
    train_losses: list[Number] = Field(default_factory=list)

    @classmethod
    def of(cls, attempt: int, result: EpisodeResult) -> EpisodeUpload:
        """The upload of one finished episode of ``attempt`` (the worker route decodes it back into an
        ``EpisodeResult``, checking its tables against the run)."""
        return cls(
            attempt=attempt,
            episode=result.episode,
            pairs=arrow_to_b64(result.pairs),
            control_steps=arrow_to_b64(result.control_steps),
            checkpoint=bytes_to_b64(result.checkpoint),
            timings=result.timings,
            train_losses=result.train_losses,
        )


class HeartbeatRequest(BaseModel):
    model_config = REQUEST
    attempt: AttemptNumber


class FinishRequest(BaseModel):
    model_config = REQUEST
    attempt: AttemptNumber
    outcome: Literal["succeeded", "cancelled", "error"]
    error: Annotated[str | None, Field(max_length=ERROR_CHARS)] = None


class GoOn(BaseModel):
    go_on: bool = Field(description="false: a cancel was requested; stop after this episode")


class Error(BaseModel):
    detail: str


# -- the codec ---------------------------------------------------------------------------------------
def bytes_to_b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def bytes_from_b64(text: str) -> bytes:
    """Raises ``ValueError`` on anything but base64."""
    return base64.b64decode(text, validate=True)


def arrow_to_b64(table: pa.Table) -> str:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return bytes_to_b64(sink.getvalue().to_pybytes())


def arrow_from_b64(text: str) -> pa.Table:
    """Raises ``ValueError`` (not base64) or ``pa.ArrowException`` (not an Arrow IPC stream)."""
    return pa.ipc.open_stream(bytes_from_b64(text)).read_all()


def arrow_from_parquet(data: bytes) -> pa.Table:
    """A table from the Parquet bytes of ``GET /runs/{id}/pairs?format=parquet``."""
    return pq.read_table(io.BytesIO(data))
