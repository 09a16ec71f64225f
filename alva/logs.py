"""Logging for the API and the workers: one JSON object per line, with `assessment_id` on every
line that concerns an assessment (`ALVA_LOG_FORMAT=text` for plain lines).

The id comes from the job being run (set by the jobs), or else from an id found in the message
(RQ's own lines name the job, whose id starts with the assessment's; uvicorn's access lines
name the path), so RQ's and uvicorn's lines carry it too.
"""

from __future__ import annotations

import logging
import re
from contextvars import ContextVar

from pythonjsonlogger.json import JsonFormatter

current_assessment: ContextVar[str | None] = ContextVar("current_assessment", default=None)
ASSESSMENT_ID = re.compile(r"\b([0-9a-f]{32})\b")


class AssessmentIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        aid = current_assessment.get()
        if aid is None:
            found = ASSESSMENT_ID.search(record.getMessage())
            aid = found.group(1) if found else None
        record.assessment_id = aid
        return True


def configure_logging(fmt: str = "json", level: str = "INFO", component: str = "alva") -> None:
    """Send every logger's records (ours, RQ's, uvicorn's) to stderr in one format."""
    handler = logging.StreamHandler()
    handler.addFilter(AssessmentIdFilter())
    if fmt == "json":
        handler.setFormatter(
            JsonFormatter(
                "%(asctime)s %(levelname)s %(name)s %(message)s %(assessment_id)s",
                rename_fields={"asctime": "time", "levelname": "level", "name": "logger"},
                static_fields={"component": component},
            )
        )
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(assessment_id)s] %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "rq.worker"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
