"""Logging: a JSON (or text) formatter that stamps every record with the current request id.

The request id lives in a context variable set by the request middleware, so log lines written
anywhere while a request is handled carry it (the batcher's worker thread passes it explicitly).
Logging is configured only by the entry point (``configure_logging``).
"""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import threading
import time

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)

_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "color_message"}


class RequestIdFilter(logging.Filter):
    """Adds ``record.request_id`` from the context (unless the call passed one in ``extra``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = request_id_var.get()
        return True


class RateLimitFilter(logging.Filter):
    """Lets at most ``burst`` records of one kind (logger, level, message template) through per
    ``window_s``, for WARNING and above; the rest are dropped and counted, and the next record of that
    kind that passes says how many were. INFO (the access lines) always passes.

    A flood of one error (e.g. uvicorn's "Too many open files" under a connection flood: 512k lines,
    270 MB in a few seconds) then costs ``burst`` lines per window instead of filling the disk."""

    def __init__(self, burst: int = 20, window_s: float = 10.0, clock=time.monotonic):
        super().__init__()
        self.burst, self.window_s, self.clock = int(burst), float(window_s), clock
        self._state: dict[tuple, list] = {}  # key -> [window start, passed, dropped]
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        key = (record.name, record.levelno, str(record.msg))
        now = self.clock()
        with self._lock:
            st = self._state.get(key)
            if st is None or now - st[0] >= self.window_s:
                dropped = st[2] if st is not None else 0
                self._state[key] = [now, 1, 0]
                if len(self._state) > 10_000:  # unbounded message texts: forget the oldest kinds
                    for k in list(self._state)[:5_000]:
                        del self._state[k]
                if dropped:
                    record.suppressed = dropped
                    record.msg = f"{record.msg} [{dropped} more like this suppressed in the last {self.window_s:g} s]"
                return True
            if st[1] < self.burst:
                st[1] += 1
                return True
            st[2] += 1
            return False


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, request_id and any ``extra`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
            "request_id": getattr(record, "request_id", None),
        }
        for k, v in vars(record).items():
            if k not in _STD_ATTRS and k not in out and not k.startswith("_"):
                out[k] = v if isinstance(v, (str, int, float, bool, type(None), list, dict)) else str(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(fmt: str = "json", level: str = "INFO") -> None:
    """Sends all logs (uvicorn's included) to stderr in the given format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RequestIdFilter())
    handler.addFilter(RateLimitFilter())
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers[:] = []
        lg.propagate = True
    logging.getLogger("uvicorn.access").setLevel(logging.WARNING)  # the service logs its own access lines
