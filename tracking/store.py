"""Opening a sqlite MLflow store from several processes at once: it is created exactly once.

MLflow creates a missing sqlite store, and migrates its schema, in whichever process opens it
first (``SqlAlchemyStore.__init__``, run by ``MlflowClient(uri)``). Two processes doing that at
the same moment break each other's alembic migration (``CommandError: Online migration
expected to match one row``, ``No such index``, ``duplicate column name``), and a reader
opening a half-made store runs the migration a second time. So every process builds its store
under an inter-process lock beside the database (``<db>.lock``): the first creates and migrates
it, the others wait, then find it complete. Its connections also wait for a busy database (the
sqlite busy timeout) instead of failing with ``database is locked``.
"""

from __future__ import annotations

from pathlib import Path

import filelock
from mlflow import MlflowClient
from sqlalchemy.engine import make_url

__all__ = ["BUSY_TIMEOUT_S", "open_sqlite_store", "sqlite_database"]

BUSY_TIMEOUT_S = 60  # a connection waits this long for another process's write to end
LOCK_TIMEOUT_S = 600  # creating and migrating a store takes seconds; this means a hung process


def sqlite_database(tracking_uri: str) -> Path | None:
    """The database file of a ``sqlite:///PATH[?query]`` URI; None for others and in-memory."""
    if not tracking_uri.startswith("sqlite:///"):
        return None
    database = make_url(tracking_uri).database
    return Path(database) if database and database != ":memory:" else None


def open_sqlite_store(tracking_uri: str) -> MlflowClient:
    """A client for the sqlite store ``tracking_uri``, which is created (with its folder) and
    migrated if needed, by one process at a time.

    Only the store's construction is serialised, for every process: it is where MLflow creates
    and migrates the schema and the default experiment, and on a store that exists it takes
    milliseconds. Later reads and writes run concurrently, each waiting up to
    ``BUSY_TIMEOUT_S`` for a busy database. The client's URI carries that wait as
    ``?timeout=`` (a sqlite3.connect argument, taken from the URL's query by SQLAlchemy's
    pysqlite dialect); what is shown to the user stays the URI the user gave."""
    database = sqlite_database(tracking_uri)
    if database is None:
        return MlflowClient(tracking_uri=tracking_uri)
    if "timeout" not in make_url(tracking_uri).query:
        tracking_uri += f"{'&' if '?' in tracking_uri else '?'}timeout={BUSY_TIMEOUT_S}"
    database.parent.mkdir(parents=True, exist_ok=True)
    lock = database.with_name(database.name + ".lock")
    import mlflow.store.tracking.sqlalchemy_store  # noqa: F401  (a second's import, not under the lock)

    try:
        with filelock.FileLock(lock, timeout=LOCK_TIMEOUT_S):
            return MlflowClient(tracking_uri=tracking_uri)  # builds (creates, migrates) the store
    except filelock.Timeout:
        from tracking.mlflow_logger import TrackingError  # which imports this module

        raise TrackingError(
            f"another process has held {lock} for {LOCK_TIMEOUT_S} s while opening the MLflow "
            f"store {database}; if no sweep or report is starting, end the one that hangs") from None
