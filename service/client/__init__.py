"""The Python client of a running service (``Client``) and the presets both the CLI and the
dashboard submit."""

from service.client.http_client import Client, EvaluationFailed, NotReady, ServiceError

__all__ = ["Client", "EvaluationFailed", "NotReady", "ServiceError"]
