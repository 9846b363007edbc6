"""When the job manager queues an experiment's evaluation: a setting of the service
(``SANEX_EVALUATE``), apart from the manager so that reading the settings imports no engine."""

from __future__ import annotations

from enum import StrEnum


class Evaluate(StrEnum):
    """When an experiment's evaluation is queued."""

    ON_END = "on_end"  # its stages as the runs store their checkpoints, its report once they end
    ON_REQUEST = "on_request"  # nothing until a report or figure of it is asked for
