"""What the service tells Prometheus (``GET /metrics``) and how it logs (``--log-format json``).

The gauges and the episode histogram are read from the catalog at each scrape, so they hold
across restarts and count what standalone workers stored as well; the request-latency
histogram is this process's, measured by a pure ASGI middleware from a request's arrival to
its response's start (an event stream counts until its first byte). One registry per app:
nothing is built at import time.
"""

from __future__ import annotations

import json
import logging
import logging.config
import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector

from storage.catalog import Catalog
from storage.states import RunStatus

# Seconds. An episode takes from well under a second (a smoke test) to minutes (the thesis'
# 200 steps under pycma); a request from a millisecond to a report's minute.
EPISODE_BUCKETS = (0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)
UVICORN_LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access")  # their records go through the root's handler
REQUEST_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class CatalogCollector(Collector):
    """Runs by status, the queue's depth, episodes stored and their durations, worker processes alive."""

    def __init__(self, catalog: Catalog, workers: Callable[[], list[dict]]) -> None:
        self.catalog, self.workers = catalog, workers

    def collect(self) -> Iterator[Any]:
        counts = self.catalog.run_status_counts()
        runs = GaugeMetricFamily("sanex_runs", "Runs by status", labels=["status"])
        for status in RunStatus:
            runs.add_metric([status.value], counts.get(status.value, 0))
        yield runs
        yield GaugeMetricFamily(
            "sanex_queue_depth", "Runs waiting for a worker", value=counts.get(RunStatus.QUEUED.value, 0)
        )
        cumulative, count, total = self.catalog.episode_durations(EPISODE_BUCKETS)
        yield GaugeMetricFamily("sanex_episodes_stored", "Episodes stored, over all runs", value=count)
        episodes = HistogramMetricFamily("sanex_episode_duration_seconds", "Wall time of a stored episode")
        buckets = [(repr(b), c) for b, c in zip(EPISODE_BUCKETS, cumulative, strict=True)] + [("+Inf", count)]
        episodes.add_metric([], buckets, sum_value=total)
        yield episodes
        alive = sum(1 for w in self.workers() if w.get("alive"))
        yield GaugeMetricFamily("sanex_worker_processes_alive", "The executor's worker processes alive", value=alive)


class RequestTimer:
    """ASGI middleware: each request's latency into ``histogram``, by method, route and status."""

    def __init__(self, app, histogram: Histogram) -> None:
        self.app, self.histogram = app, histogram

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()

        async def timed_send(message) -> None:
            if message["type"] == "http.response.start":
                route = scope.get("route")  # the route's template, not the path: ids would explode the labels
                path = getattr(route, "path", "unmatched")
                self.histogram.labels(scope["method"], path, str(message["status"])).observe(
                    time.perf_counter() - start
                )
            await send(message)

        await self.app(scope, receive, timed_send)


def request_histogram(registry: CollectorRegistry) -> Histogram:
    return Histogram(
        "sanex_request_duration_seconds",
        "From a request's arrival to its response's start",
        ["method", "route", "status"],
        buckets=REQUEST_BUCKETS,
        registry=registry,
    )


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time (UTC), level, logger, message (and the exception, if any)."""

    converter = time.gmtime

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(log_format: str) -> dict:
    """Logging for ``sanex serve`` (``text`` or ``json``); returns uvicorn's log config to match."""
    formatter = (
        {"()": JsonFormatter} if log_format == "json" else {"format": "%(asctime)s %(name)s %(levelname)s %(message)s"}
    )
    config = {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"sanex": formatter},
        "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": "sanex", "stream": "ext://sys.stderr"}},
        "root": {"handlers": ["stderr"], "level": "INFO"},
        "loggers": {
            name: {"handlers": [], "propagate": True} for name in ("uvicorn", "uvicorn.error", "uvicorn.access")
        },
    }
    logging.config.dictConfig(config)
    return config
