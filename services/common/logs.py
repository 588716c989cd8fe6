"""Logging: readable lines by default, JSON lines with ``--log-json`` for log shippers. A
``request_id`` passed as ``extra`` is part of every line, so one request can be followed
through the gateway and the stage services."""

from __future__ import annotations

import json
import logging
import re
import time
import uuid

from services.common.errors import InvalidInput

REQUEST_ID_KEY = "x-request-id"  # a request id's REST header and gRPC metadata key, both ways
# a client's request id is written into every log line of its request: one printable token
CLIENT_REQUEST_ID = re.compile(r"[\x21-\x7e]{1,128}")


def request_id_or_new(sent: str | None, length: int = 16) -> str:
    """The request id a client sent (REST ``x-request-id``, gRPC ``request_id`` or metadata), or a
    new one when it sent none. One that is not 1-128 printable ASCII characters without spaces is
    refused: a line break in it would forge log lines, and 100 KB of it was echoed back."""
    if not sent:
        return uuid.uuid4().hex[:length]
    if not CLIENT_REQUEST_ID.fullmatch(sent):
        raise InvalidInput(
            f"the request id ({len(sent)} characters) must be 1-128 printable ASCII characters without "
            "spaces or line breaks; send another, or none and the server makes one"
        )
    return sent


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if getattr(record, "request_id", None):
            out["request_id"] = record.request_id
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        rid = getattr(record, "request_id", None)
        return f"{line} [request {rid}]" if rid else line


def configure(level: str = "INFO", json_lines: bool = False) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if json_lines
        else TextFormatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)  # it logs every CPU variant it tries
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request is noise in a CLI
