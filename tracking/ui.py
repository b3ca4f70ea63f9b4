"""The MLflow UI: the address that opens a sweep's experiment on its training runs, and the
lines a sweep (or a campaign) ends with to say where its runs are and how to open them.

MLflow 3's UI opens an experiment on its GenAI page ("Send your first trace to MLflow") unless
the address asks for the model-training view, ``workflowType=machine_learning`` (the
experiment tag ``schema.EXPERIMENT_KIND`` alone does not change that in MLflow 3.18, nor does
the experiments list's link). Sorted by creation time, its runs table shows the sweep's parent
run with the trials folded under it; sorted by run name it lists every run, so the link asks
for that order (the trials are named from suite, task, algo, swept values and seed).
"""

from __future__ import annotations

from collections.abc import Sequence
from urllib.parse import quote, urlencode

from mlflow.exceptions import MlflowException

from preforl.errors import PreforlError
from tracking.mlflow_logger import WEB_SCHEMES, make_client

__all__ = ["RUNS_VIEW", "UI_HOST", "UI_PORT", "experiment_link", "ui_address", "ui_lines"]

UI_HOST = "127.0.0.1"  # where ``mlflow ui`` listens by default
UI_PORT = 5000  # ``mlflow ui``'s default port
# The runs table of the model-training view, every run listed (not folded under its parent)
RUNS_VIEW = {"workflowType": "machine_learning", "orderByKey": "tags.`mlflow.runName`",
             "orderByAsc": "true"}


def _is_server(tracking_uri: str) -> bool:
    return tracking_uri.partition("://")[0] in WEB_SCHEMES


def ui_address(tracking_uri: str, port: int = UI_PORT) -> str:
    """Where the UI answers: a tracking server serves it at its own address; a store (sqlite,
    a database) is shown by ``mlflow ui`` on this machine, at ``port``."""
    if _is_server(tracking_uri):
        return tracking_uri.partition("?")[0].rstrip("/")
    return f"http://{UI_HOST}:{port}"


def experiment_link(tracking_uri: str, experiment_id: str, port: int = UI_PORT) -> str:
    """The address that opens the experiment on its runs table (``RUNS_VIEW``)."""
    query = urlencode(RUNS_VIEW, quote_via=quote)
    return f"{ui_address(tracking_uri, port)}/#/experiments/{experiment_id}/runs?{query}"


def ui_lines(tracking_uri: str, experiments: Sequence[str], port: int = UI_PORT,
             heading: str | None = None) -> str:
    """Where the experiments' runs are and how to open them: the ``mlflow ui`` command for a
    store (none for a tracking server, which serves the UI), then each experiment's link.
    ``heading`` names a campaign's experiments; one experiment is named on the first line."""
    ids = _experiment_ids(tracking_uri, experiments)
    single = heading is None and len(experiments) == 1
    server = _is_server(tracking_uri)
    lines = [f"MLflow: experiment {experiments[0]!r} at {tracking_uri}" if single else
             f"MLflow: {heading or 'experiments'} at {tracking_uri}"]
    if not server:
        lines.append(f"  mlflow ui --backend-store-uri {tracking_uri} --port {port}")
    for name in experiments:
        if name not in ids:
            lines.append(f"  {'' if single else name + ': '}(experiment not found there)")
        else:
            link = experiment_link(tracking_uri, ids[name], port)
            lines.append(f"  {'open' if server else 'then open'} {link}" if single else
                         f"  {name}: {link}")
    if not server:
        lines.append(f"  (with mlflow ui --port N, put N for {port} in the "
                     f"link{'' if single else 's'})")
    return "\n".join(lines)


def _experiment_ids(tracking_uri: str, experiments: Sequence[str]) -> dict[str, str]:
    """Each experiment's id; those the store does not hold (or cannot be asked for) left out."""
    ids = {}
    try:
        client = make_client(tracking_uri)
        for name in experiments:
            experiment = client.get_experiment_by_name(name)
            if experiment is not None:
                ids[name] = experiment.experiment_id
    except (PreforlError, MlflowException, OSError):
        pass
    return ids
