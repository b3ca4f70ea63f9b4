"""Tracking writes that outlive a tracking-server outage: kept in order and retried.

The sweep driver logs through an ``Outbox``. A write that fails while the server's ``/health``
does not answer stays queued, with every later write behind it, and the queue is retried until
the server is back; a write that fails while the server is healthy is a real error and is
raised. Nothing is dropped: at the end of a sweep ``drain`` waits a bounded time for the server
and then fails with a message saying what was not logged. Writes must be idempotent (metrics
carry the timestamp of their first attempt, params skip keys already logged), since one that
reached the server just before the outage may be sent again.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
import urllib.request
from collections import deque
from collections.abc import Callable, Iterator

from tracking.mlflow_logger import TrackingError

__all__ = ["Outbox"]

log = logging.getLogger(__name__)

# MLflow retries a request to a dead server for minutes (7 retries, backoff 2 s); the outbox
# retries itself, so one attempt gives up after a few seconds and the Tune loop goes on.
_QUICK_HTTP = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
               "MLFLOW_HTTP_REQUEST_TIMEOUT": "30"}


class Outbox:
    """An ordered queue of tracking writes (callables) to ``tracking_uri``."""

    def __init__(self, tracking_uri: str, retry_every: float = 5.0) -> None:
        self.tracking_uri = tracking_uri
        self.retry_every = retry_every
        self.pending: deque[Callable[[], None]] = deque()
        self.outage_since: float | None = None
        self._health = (tracking_uri.rstrip("/") + "/health"
                        if tracking_uri.startswith(("http://", "https://")) else None)
        self._next_try = 0.0

    def put(self, write: Callable[[], None]) -> None:
        self.pending.append(write)
        self.flush()

    def flush(self) -> bool:
        """Sends the queued writes in order; True when none is left. During an outage it tries
        again at most every ``retry_every`` seconds, and only once the server answers."""
        if self.outage_since is not None:
            if time.monotonic() < self._next_try or not self.server_answers():
                self._next_try = time.monotonic() + self.retry_every
                return not self.pending
        while self.pending:
            try:
                with _quick_http_failures():
                    self.pending[0]()
            except Exception:
                if self._health is None or self.server_answers():
                    raise
                self._start_outage()
                return False
            self.pending.popleft()
        if self.outage_since is not None:
            log.warning("MLflow tracking server %s is back after %.0f s; the queued writes are "
                        "logged", self.tracking_uri, time.monotonic() - self.outage_since)
            self.outage_since = None
        return True

    def drain(self, timeout: float) -> None:
        """Flushes, waiting up to ``timeout`` seconds for the server; raises if writes remain."""
        deadline = time.monotonic() + timeout
        while not self.flush():
            if time.monotonic() > deadline:
                assert self.outage_since is not None  # flush() returned False: an outage began
                raise TrackingError(
                    f"the MLflow tracking server {self.tracking_uri} has not answered for "
                    f"{time.monotonic() - self.outage_since:.0f} s; {len(self.pending)} writes "
                    f"(metrics, statuses, checkpoints) were not logged. The trials' results "
                    f"stay in the Ray storage folder")
            time.sleep(max(0.0, min(self._next_try - time.monotonic(), self.retry_every)))

    def _start_outage(self) -> None:
        if self.outage_since is None:
            self.outage_since = time.monotonic()
            log.warning("MLflow tracking server %s does not answer; queueing writes and retrying "
                        "every %.0f s", self.tracking_uri, self.retry_every)
        self._next_try = time.monotonic() + self.retry_every

    def server_answers(self) -> bool:
        """Whether the server's ``/health`` answers (asked only of an http(s) server)."""
        assert self._health is not None  # asked only where there is a health URL
        try:
            with urllib.request.urlopen(self._health, timeout=5) as reply:
                reply.read()
            return True
        except OSError:
            return False


@contextlib.contextmanager
def _quick_http_failures() -> Iterator[None]:
    saved = {name: os.environ.get(name) for name in _QUICK_HTTP}
    os.environ.update(_QUICK_HTTP)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
