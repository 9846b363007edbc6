"""``create_app(settings)``: the FastAPI app, its catalog, its job manager and executor.

Nothing is built at import time: the lifespan opens the DuckDB file (this process is its only
writer), starts the executor's workers and the job manager, and stops them again.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from prometheus_client import CollectorRegistry
from starlette.exceptions import HTTPException as StarletteHTTPException

from engine.variants import check_unique
from service.api.deps import reject_unknown_query
from service.api.observability import CatalogCollector, RequestTimer, request_histogram
from service.api.routers import evaluation, experiments, health, metrics, recordings, runs, workers
from service.api.security import Guard
from service.api.settings import Settings
from service.artifacts.visualise import LiveHub
from service.dashboard import routes as dashboard
from service.dashboard.pages import WebViewerFiles
from service.jobs.manager import JobManager
from storage.catalog import Catalog
from workers.executors import Executor, LocalPoolExecutor


def make_executor(settings: Settings) -> Executor:
    if settings.executor == "ray":
        from workers.ray_executor import RayExecutor  # imported only when asked for

        return RayExecutor(settings.ray_address, settings.workers)
    return LocalPoolExecutor(settings.workers)


def create_app(settings: Settings) -> FastAPI:
    """PluginConflict when an installed strategy plugin shadows a variant name: the service refuses to start."""
    check_unique()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        catalog = Catalog(settings.database, memory_limit=settings.duckdb_memory_limit)
        live = LiveHub(catalog)
        jobs = JobManager(
            catalog,
            make_executor(settings),
            settings.lease_seconds,
            listeners=[live],
            evaluation_attempts=settings.max_attempts,
            evaluate=settings.evaluate,
        )
        app.state.settings, app.state.catalog, app.state.jobs, app.state.live = settings, catalog, jobs, live
        app.state.web_viewer = WebViewerFiles(settings.data_dir)
        registry.register(CatalogCollector(catalog, jobs.executor.workers))
        jobs.start()
        try:
            yield
        finally:
            jobs.stop()
            live.close()
            catalog.close()

    # /docs with its assets served from here (fastapi-offline), not from a CDN; /redoc is the
    # dashboard's (service.dashboard.routes), from the same package's copy of ReDoc.
    app = FastAPIOffline(
        redoc_url=None,
        static_url=dashboard.DOCS_ASSETS,
        title="sanex",
        version="0.1.0",
        lifespan=lifespan,
        description="State-action novelty exploration of a simulated KUKA iiwa: experiments, runs, pairs.",
    )
    for module in (health, metrics, experiments, runs, evaluation, recordings, workers, dashboard):
        app.include_router(module.router, dependencies=[Depends(reject_unknown_query)])
    app.mount("/ui/static", StaticFiles(directory=dashboard.STATIC_DIR), name="dashboard-static")
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    token = settings.token.get_secret_value() if settings.token is not None else None
    app.add_middleware(Guard, token=token, max_body_bytes=settings.max_body_bytes)
    registry = app.state.registry = CollectorRegistry()  # GET /metrics; the catalog's share joins at start-up
    app.add_middleware(RequestTimer, histogram=request_histogram(registry))
    return app


def _json_safe(value: Any) -> Any:
    """Echoed input can hold inf or NaN, which JSON cannot carry: send those as text."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    return JSONResponse(status_code=422, content={"detail": _json_safe(jsonable_encoder(exc.errors()))})


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    """As FastAPI's own handler, but a 405's ``Allow`` lists every method of the path, not
    only those of the first route that matched it."""
    if exc.status_code == 400:  # FastAPI's "error parsing the body": still invalid input, naming the body
        return JSONResponse(
            status_code=422,
            content={
                "detail": [
                    {"loc": ["body"], "msg": f"the body could not be parsed: {exc.detail}", "type": "body_unparsable"}
                ]
            },
        )
    response = await http_exception_handler(request, exc)
    if exc.status_code == 405:
        methods = set()
        for route in request.app.routes:
            if isinstance(route, APIRoute) and route.path_regex.match(request.url.path):
                methods |= route.methods
        response.headers["Allow"] = ", ".join(sorted(methods))
    return response
