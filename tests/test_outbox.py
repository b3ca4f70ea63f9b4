"""The tracking outbox: writes queued during a server outage are replayed in order; real errors
and a server that never comes back fail with a message."""

import pytest

from tests.servers import free_port
from tracking.mlflow_logger import TrackingError
from tracking.outbox import Outbox


class FlakyServer:
    """A stand-in for the tracking server: writes fail while it is down."""

    def __init__(self) -> None:
        self.up = True
        self.logged: list[str] = []

    def write(self, name: str):
        def send() -> None:
            if not self.up:
                raise ConnectionError("connection refused")
            self.logged.append(name)
        return send


@pytest.fixture
def flaky(monkeypatch):
    server = FlakyServer()
    monkeypatch.setattr(Outbox, "server_answers", lambda self: server.up)
    return server


def test_writes_during_an_outage_are_replayed_in_order(flaky):
    outbox = Outbox("http://127.0.0.1:5000", retry_every=0)
    outbox.put(flaky.write("a"))
    flaky.up = False
    outbox.put(flaky.write("b"))
    outbox.put(flaky.write("c"))
    assert flaky.logged == ["a"] and len(outbox.pending) == 2 and outbox.outage_since
    assert not outbox.flush()  # still down
    flaky.up = True
    assert outbox.flush()
    assert flaky.logged == ["a", "b", "c"] and outbox.outage_since is None


def test_a_failing_write_to_a_healthy_server_is_raised(flaky):
    def rejected() -> None:
        raise ValueError("bad metric")

    with pytest.raises(ValueError, match="bad metric"):
        Outbox("http://127.0.0.1:5000").put(rejected)


def test_a_failing_write_to_a_local_store_is_raised():
    with pytest.raises(ConnectionError):
        Outbox("sqlite:///x.db").put(_refused)


def test_a_server_that_never_returns_fails_the_drain_with_a_message():
    outbox = Outbox(f"http://127.0.0.1:{free_port()}", retry_every=0.1)  # nobody listens
    outbox.put(_refused)
    outbox.put(_refused)
    with pytest.raises(TrackingError, match=r"has not answered for \d+ s; 2 writes .* not logged"):
        outbox.drain(timeout=0.5)


def _refused() -> None:
    raise ConnectionError("connection refused")
