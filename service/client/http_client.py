"""The HTTP client side: ``Client`` for Python, and what the CLI builds on (submit an
experiment and follow its events with progress bars; wait for its report, which evaluation jobs
compute on the service's workers)."""

from __future__ import annotations

import io
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pyarrow as pa
import pyarrow.parquet as pq

DEFAULT_URL = "http://127.0.0.1:8000"
# Every client reads these (a token on the command line would show in the process list).
URL_ENV, TOKEN_ENV = "SANEX_URL", "SANEX_TOKEN"
RECONNECT_SECONDS = 60.0  # how long a follower keeps reconnecting to a stream that broke off
RETRY_SECONDS = 1.0  # the pause before each reconnection
RETRY_AFTER_SECONDS = 5.0  # the pause between asks for a report when the service's 202 names none

T = TypeVar("T")


def service_url(url: str | None = None) -> str:
    """``url``, else ``$SANEX_URL``, else the local service."""
    return url or os.environ.get(URL_ENV) or DEFAULT_URL


def auth_headers(token: str | None = None) -> dict[str, str]:
    """The bearer token ``token``, else ``$SANEX_TOKEN``'s, as a header (none without one)."""
    token = token if token is not None else os.environ.get(TOKEN_ENV)
    return {"Authorization": f"Bearer {token}"} if token else {}


class ServiceError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class NotReady(Exception):
    """A report or figure not stored yet: its evaluation jobs are queued or running (``202``).
    ``evaluation``: their progress (GET /experiments/{id}/evaluation's body); ``retry_after``:
    the seconds the service asks to wait before asking again."""

    def __init__(self, evaluation: dict[str, Any], retry_after: float) -> None:
        super().__init__(f"not stored yet: its evaluation is {evaluation_line(evaluation)}")
        self.evaluation = evaluation
        self.retry_after = retry_after


class EvaluationFailed(ServiceError):
    """A report or figure whose evaluation failed (``409``): ``evaluation`` names the failed job
    and its error; ``Client.retry_evaluation`` queues it again."""

    def __init__(self, message: str, evaluation: dict[str, Any]) -> None:
        super().__init__(409, message)
        self.evaluation = evaluation


def evaluation_line(evaluation: dict[str, Any]) -> str:
    """An evaluation's progress in one line: "running, 3 of 9 jobs done (1 running, 0 failed)"."""
    return (
        f"{evaluation['status']}, {evaluation['jobs_done']} of {evaluation['jobs_total']} jobs done "
        f"({evaluation['jobs_running']} running, {evaluation['jobs_failed']} failed)"
    )


def _retry_after(response: httpx.Response) -> float:
    """The seconds of a ``Retry-After`` header (a date or nothing: ``RETRY_AFTER_SECONDS``)."""
    try:
        return max(0.0, float(response.headers["Retry-After"]))
    except (KeyError, ValueError):
        return RETRY_AFTER_SECONDS


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        return response.text
    if isinstance(detail, list):
        return "; ".join(f"{'.'.join(str(p) for p in d.get('loc', [])[1:]) or 'body'}: {d.get('msg')}" for d in detail)
    return str(detail)


def _refused(response: httpx.Response) -> None:
    """Raise ``ServiceError`` for a refusal (4xx, 5xx)."""
    if response.status_code >= 400:
        raise ServiceError(response.status_code, _detail(response))


def request(client: httpx.Client, method: str, path: str, **kwargs) -> Any:
    response = client.request(method, path, **kwargs)
    _refused(response)
    return response


def _point_label(run: dict[str, Any]) -> str:
    """A run's grid point as its progress bar names it (nothing without one)."""
    return "".join(f" {field}={value}" for field, value in run.get("grid_point", {}).items())


def submit(client: httpx.Client, body: dict[str, Any]) -> tuple[dict, bool]:
    response = request(client, "POST", "/experiments", json=body)
    return response.json(), response.status_code == 201


def stream_events(client: httpx.Client, path: str, last_id: str | None = None) -> Iterator[tuple[str | None, str, Any]]:
    """One connection to the server-sent events of ``path`` (after ``last_id``, if given), as
    (id, event, data) until the server closes it."""
    headers = {"Accept": "text/event-stream"} | ({"Last-Event-ID": last_id} if last_id is not None else {})
    with client.stream("GET", path, headers=headers) as response:
        if response.status_code >= 400:
            response.read()
            _refused(response)
        event_id, event, data = None, "message", []
        for line in response.iter_lines():
            if not line:  # a blank line ends an event
                if data:
                    yield event_id, event, json.loads("\n".join(data))
                event_id, event, data = None, "message", []
            elif line.startswith(":"):
                continue  # a comment: the server's keep-alive
            else:
                field, _, value = line.partition(":")
                value = value.removeprefix(" ")
                if field == "id":
                    event_id = value
                elif field == "event":
                    event = value
                elif field == "data":
                    data.append(value)


def events(client: httpx.Client, path: str) -> Iterator[tuple[str, Any]]:
    """The server-sent events of ``path`` as (event, data) until its ``end`` event. When the
    connection breaks (the service restarts, the network drops), reconnect with the last id
    seen, so no event is lost; give up after ``RECONNECT_SECONDS`` without a connection."""
    last_id: str | None = None
    broken_since: float | None = None
    while True:
        try:
            for event_id, event, data in stream_events(client, path, last_id):
                broken_since = None
                if event_id is not None:
                    last_id = event_id
                yield event, data
                if event == "end":
                    return
        except httpx.TransportError:
            pass
        # The stream ended without its end event, or broke: reconnect.
        broken_since = broken_since or time.monotonic()
        if time.monotonic() - broken_since > RECONNECT_SECONDS:
            raise httpx.ConnectError(f"the event stream {path} broke off and did not come back")
        time.sleep(RETRY_SECONDS)


def follow(client: httpx.Client, experiment_id: str, show_progress: bool = True) -> dict:
    """Follow the experiment's event stream until every run has ended, with one progress bar
    per run; return the experiment as it ended."""
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def show(run_id: str, run: dict) -> None:
        bar = bars[run_id]
        bar.update(run["episodes_done"] - bar.n)
        bar.set_postfix_str(run["status"])

    try:
        for event, data in events(client, f"/experiments/{experiment_id}/events"):
            if event == "experiment":
                for i, r in enumerate(data["runs"]):
                    bars.setdefault(
                        r["id"],
                        tqdm(
                            total=r["episodes_total"],
                            desc=f"{r['variant']:>11} seed {r['seed']}{_point_label(r)}",
                            unit="ep",
                            position=i,
                            leave=True,
                            disable=not show_progress,
                        ),
                    )
                    show(r["id"], r)
            elif event in ("run", "episode"):
                show(data["run_id"], data)
        return request(client, "GET", f"/experiments/{experiment_id}").json()
    finally:
        for bar in bars.values():
            bar.close()


class Client:
    """The service from Python. ``url`` defaults to ``$SANEX_URL`` (else the local service),
    ``token`` to ``$SANEX_TOKEN`` (sent as the bearer token when set). Every call raises
    ``ServiceError`` (the status and the service's detail) when the service refuses it, and
    ``httpx.HTTPError`` when it cannot be reached. Ids starting ``run_`` name runs, others
    experiments (where a call takes either). A report and its figures wait for the evaluation
    jobs that compute them (``NotReady`` when they do not; ``EvaluationFailed`` when one failed)."""

    def __init__(self, url: str | None = None, token: str | None = None, timeout: float | None = 60.0) -> None:
        self.url = service_url(url)
        self.http = httpx.Client(base_url=self.url, timeout=timeout, headers=auth_headers(token))

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _get(self, path: str, **params: Any) -> Any:
        return request(self.http, "GET", path, params=_given(params)).json()

    def submit(self, body: dict[str, Any]) -> dict:
        """The experiment of ``body`` (POST /experiments' fields): created, or the existing one
        with the same specification."""
        return submit(self.http, body)[0]

    def wait(self, experiment_id: str, progress: bool = True) -> dict:
        """Follow the experiment's events until every run has ended (progress bars on stderr)."""
        return follow(self.http, experiment_id, show_progress=progress)

    def experiments(self, **filters: Any) -> list[dict]:
        return self._get("/experiments", **filters)

    def experiment(self, experiment_id: str) -> dict:
        return self._get(f"/experiments/{experiment_id}")

    def runs(self, **filters: Any) -> list[dict]:
        return self._get("/runs", **filters)

    def run(self, run_id: str) -> dict:
        return self._get(f"/runs/{run_id}")

    def status(self, some_id: str) -> dict:
        return self.run(some_id) if _is_run(some_id) else self.experiment(some_id)

    def pairs(self, run_id: str, episode_from: int | None = None, episode_to: int | None = None) -> pa.Table:
        params = {"format": "parquet", "episode_from": episode_from, "episode_to": episode_to}
        response = request(self.http, "GET", f"/runs/{run_id}/pairs", params=_given(params))
        return pq.read_table(io.BytesIO(response.content))

    def evaluation(self, experiment_id: str, checkpoints: list[int] | None = None) -> dict:
        """How far the evaluation of the report is: status, jobs_total, jobs_done, jobs_failed,
        jobs_running, and the first failed job and its error."""
        return self._get(f"/experiments/{experiment_id}/evaluation", checkpoints=_checkpoints(checkpoints))

    def retry_evaluation(self, experiment_id: str, checkpoints: list[int] | None = None) -> dict:
        """Queue the failed evaluation jobs again (and what the report still needs); its progress."""
        params = _given({"checkpoints": _checkpoints(checkpoints)})
        return request(self.http, "POST", f"/experiments/{experiment_id}/evaluation", params=params).json()

    def report(
        self,
        experiment_id: str,
        checkpoints: list[int] | None = None,
        format: str = "json",
        *,
        wait: bool = True,
        timeout: float | None = None,
        progress: Callable[[dict], None] | None = None,
    ) -> Any:
        """The report (JSON as a dict; "markdown" or "html" as text). Evaluation jobs on the
        service's workers compute it: ``wait`` asks again while they go, as often as the service's
        Retry-After says, for at most ``timeout`` seconds (None: until it is stored), handing each
        progress seen to ``progress``; then, or at once without ``wait``, ``NotReady``.
        ``EvaluationFailed`` if a job of it failed."""
        params = _given({"format": format, "checkpoints": _checkpoints(checkpoints)})

        def fetch() -> Any:
            response = self.http.get(f"/experiments/{experiment_id}/report", params=params)
            self._check_stored(response, experiment_id, checkpoints)
            return response.json() if format == "json" else response.text

        return _when_stored(fetch, wait, timeout, progress)

    def figure(
        self,
        experiment_id: str,
        name: str,
        format: str,
        path: str | Path,
        checkpoints: list[int] | None = None,
        *,
        wait: bool = True,
        timeout: float | None = None,
        progress: Callable[[dict], None] | None = None,
    ) -> Path:
        """One figure of the report (``format`` "png" or "svg"), streamed into ``path``; waits for
        its evaluation as ``report`` does."""
        url = f"/experiments/{experiment_id}/figures/{name}.{format}"
        params = _given({"checkpoints": _checkpoints(checkpoints)})

        def fetch() -> Path:
            return self._download(url, path, lambda r: self._check_stored(r, experiment_id, checkpoints), **params)

        return _when_stored(fetch, wait, timeout, progress)

    def _check_stored(self, response: httpx.Response, experiment_id: str, checkpoints: list[int] | None) -> None:
        """Raise ``NotReady`` for a ``202``, ``EvaluationFailed`` for a ``409`` of a failed
        evaluation, ``ServiceError`` for any other refusal."""
        if response.status_code == 202:
            raise NotReady(response.json(), _retry_after(response))
        if response.status_code == 409:
            try:
                evaluation = self.evaluation(experiment_id, checkpoints)
            except ServiceError:  # nothing stored yet to evaluate: the report's 409 says so
                evaluation = {}
            if evaluation.get("status") == "failed":
                raise EvaluationFailed(_detail(response), evaluation)
        _refused(response)

    def recording(self, some_id: str, path: str | Path, control_stride: int | None = None) -> Path:
        """The .rrd of a run or an experiment, streamed into ``path``; ``control_stride`` keeps
        every n-th control step."""
        kind = "runs" if _is_run(some_id) else "experiments"
        params = _given({"control_stride": control_stride})
        return self._download(f"/{kind}/{some_id}/recording.rrd", path, _refused, **params)

    def dataset(self, run_id: str, format: str, path: str | Path) -> Path:
        """A run's dataset (``format`` "minari" or "hf"; service/artifacts/datasets.py), a zip of its
        directory, streamed into ``path``."""
        return self._download(f"/runs/{run_id}/dataset", path, _refused, format=format)

    def _download(self, url: str, path: str | Path, check: Callable[[httpx.Response], None], **params: Any) -> Path:
        """``url``'s body streamed into ``path``, once ``check`` let its answer through (read)."""
        path = Path(path)
        with self.http.stream("GET", url, params=params) as response:
            if response.status_code != 200:
                response.read()
                check(response)
            with path.open("wb") as out:
                for chunk in response.iter_bytes():
                    out.write(chunk)
        return path

    def cancel(self, some_id: str) -> dict:
        kind = "runs" if _is_run(some_id) else "experiments"
        return request(self.http, "POST", f"/{kind}/{some_id}/cancel").json()

    def delete(self, experiment_id: str) -> None:
        request(self.http, "DELETE", f"/experiments/{experiment_id}")


def _when_stored(
    fetch: Callable[[], T], wait: bool, timeout: float | None, progress: Callable[[dict], None] | None
) -> T:
    """``fetch()``, asked again after each ``NotReady`` as long as ``wait`` and ``timeout`` allow."""
    deadline = math.inf if timeout is None else time.monotonic() + timeout
    while True:
        try:
            return fetch()
        except NotReady as not_ready:
            left = deadline - time.monotonic()
            if not wait or left <= 0:
                raise
            if progress is not None:
                progress(not_ready.evaluation)
            time.sleep(min(not_ready.retry_after, left))


def _checkpoints(checkpoints: list[int] | None) -> str | None:
    return ",".join(map(str, checkpoints)) if checkpoints else None


def _given(params: dict[str, Any]) -> dict[str, Any]:
    """The query parameters with a value (None: left to the service's default)."""
    return {k: v for k, v in params.items() if v is not None}


def _is_run(some_id: str) -> bool:
    return some_id.startswith("run_")
