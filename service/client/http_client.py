"""The HTTP client side: ``Client`` for Python, and what the CLI builds on (submit an
experiment and follow its events with progress bars)."""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pyarrow as pa
import pyarrow.parquet as pq

DEFAULT_URL = "http://127.0.0.1:8000"
# Every client reads these (a token on the command line would show in the process list).
URL_ENV, TOKEN_ENV = "SANEX_URL", "SANEX_TOKEN"
RECONNECT_SECONDS = 60.0  # how long a follower keeps reconnecting to a stream that broke off
RETRY_SECONDS = 1.0  # the pause before each reconnection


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


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        return response.text
    if isinstance(detail, list):
        return "; ".join(f"{'.'.join(str(p) for p in d.get('loc', [])[1:]) or 'body'}: {d.get('msg')}" for d in detail)
    return str(detail)


def request(client: httpx.Client, method: str, path: str, **kwargs) -> Any:
    response = client.request(method, path, **kwargs)
    if response.status_code >= 400:
        raise ServiceError(response.status_code, _detail(response))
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
            raise ServiceError(response.status_code, _detail(response))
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
    experiments (where a call takes either)."""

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

    def report(self, experiment_id: str, checkpoints: list[int] | None = None, format: str = "json") -> Any:
        params = {"format": format, "checkpoints": ",".join(map(str, checkpoints)) if checkpoints else None}
        response = request(
            self.http,
            "GET",
            f"/experiments/{experiment_id}/report",
            params=_given(params),
        )
        return response.json() if format == "json" else response.text

    def figure(
        self, experiment_id: str, name: str, format: str, path: str | Path, checkpoints: list[int] | None = None
    ) -> Path:
        """One figure of the report (``format`` "png" or "svg"), streamed into ``path``."""
        params = _given({"checkpoints": ",".join(map(str, checkpoints)) if checkpoints else None})
        return self._download(f"/experiments/{experiment_id}/figures/{name}.{format}", path, **params)

    def recording(self, some_id: str, path: str | Path, control_stride: int | None = None) -> Path:
        """The .rrd of a run or an experiment, streamed into ``path``; ``control_stride`` keeps
        every n-th control step."""
        kind = "runs" if _is_run(some_id) else "experiments"
        return self._download(f"/{kind}/{some_id}/recording.rrd", path, **_given({"control_stride": control_stride}))

    def dataset(self, run_id: str, format: str, path: str | Path) -> Path:
        """A run's dataset (``format`` "minari" or "hf"; service/artifacts/datasets.py), a zip of its
        directory, streamed into ``path``."""
        return self._download(f"/runs/{run_id}/dataset", path, format=format)

    def _download(self, url: str, path: str | Path, **params: Any) -> Path:
        path = Path(path)
        with self.http.stream("GET", url, params=params) as response:
            if response.status_code >= 400:
                response.read()
                raise ServiceError(response.status_code, _detail(response))
            with path.open("wb") as out:
                for chunk in response.iter_bytes():
                    out.write(chunk)
        return path

    def cancel(self, some_id: str) -> dict:
        kind = "runs" if _is_run(some_id) else "experiments"
        return request(self.http, "POST", f"/{kind}/{some_id}/cancel").json()

    def delete(self, experiment_id: str) -> None:
        request(self.http, "DELETE", f"/experiments/{experiment_id}")


def _given(params: dict[str, Any]) -> dict[str, Any]:
    """The query parameters with a value (None: left to the service's default)."""
    return {k: v for k, v in params.items() if v is not None}


def _is_run(some_id: str) -> bool:
    return some_id.startswith("run_")
