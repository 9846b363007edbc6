"""``GET /metrics``: the service in Prometheus' text format (service.api.observability)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}, "description": "Prometheus"}},
)
def metrics(request: Request) -> Response:
    """Runs by status, queue depth, episodes stored, episode and request duration histograms,
    worker processes alive."""
    return Response(generate_latest(request.app.state.registry), media_type=CONTENT_TYPE_LATEST)
