"""The MLflow UI: the address that opens a sweep's experiment on its training runs, and the
lines a sweep (or a campaign) ends with to say where its runs are and how to open them.

MLflow 3's UI opens an experiment on its GenAI page ("Send your first trace to MLflow") unless
the address asks for the model-training view, ``workflowType=machine_learning`` (the
experiment tag ``schema.EXPERIMENT_KIND`` alone does not change that in MLflow 3.18, nor does
the experiments list's link). Its runs table shows Source, Models and Dataset by default, not
what tells trials apart, and the address cannot choose columns: only a saved view can (an
experiment tag ``mlflow.sharedViewState.ID``, opened by ``viewStateShareKey=ID``; the UI
ignores it when the address also has a search parameter such as ``orderByKey``). So the link
opens ``RUNS_VIEW``, which ``ui_lines`` saves on the experiment: every run listed by name (not
the trials folded under the sweep's parent run, as by creation time; the trials are named from
suite, task, algo, swept values and seed, so a setting's seeds sit together), the name column
wide enough to read, then task, algo, seed and the final ``eval/score``. Where the view cannot
be saved, the link asks for the same order without it (``RUNS_ORDER``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING
from urllib.parse import quote, urlencode

from mlflow.exceptions import MlflowException

from preforl.errors import PreforlError
from tracking import schema
from tracking.mlflow_logger import WEB_SCHEMES, make_client

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Experiment

__all__ = ["RUNS_ORDER", "RUNS_VIEW", "RUNS_VIEW_ID", "UI_HOST", "UI_PORT", "experiment_link",
           "save_runs_view", "ui_address", "ui_lines"]

UI_HOST = "127.0.0.1"  # where ``mlflow ui`` listens by default
UI_PORT = 5000  # ``mlflow ui``'s default port
TRAINING = {"workflowType": "machine_learning"}  # the model-training view of an experiment
RUNS_ORDER = {"orderByKey": "tags.`mlflow.runName`", "orderByAsc": "true"}  # every run, by name
RUNS_VIEW_ID = "preforl-trials"
_VIEW_TAG = f"mlflow.sharedViewState.{RUNS_VIEW_ID}"  # where MLflow 3.18's UI reads a saved view
# The saved view's state, as the UI writes one: its search facets and its table's columns
# (column ids: ``attributes.`Run Name```, ``tags.`NAME```, ``metrics.`NAME```)
RUNS_VIEW = {
    "orderByKey": RUNS_ORDER["orderByKey"], "orderByAsc": True,
    "selectedColumns": ["tags.`task`", "tags.`algo`", "tags.`seed`", f"metrics.`{schema.SCORE}`"],
    "columnOrder": ["attributes.`Run Name`", "tags.`task`", "tags.`algo`", "tags.`seed`",
                    f"metrics.`{schema.SCORE}`"],
    "columnWidths": {"attributes.`Run Name`": 360},
}
_VIEW_NAME = f"trials: task, algo, seed, {schema.SCORE}"  # in the UI's list of saved views


def _is_server(tracking_uri: str) -> bool:
    return tracking_uri.partition("://")[0] in WEB_SCHEMES


def ui_address(tracking_uri: str, port: int = UI_PORT) -> str:
    """Where the UI answers: a tracking server serves it at its own address; a store (sqlite,
    a database) is shown by ``mlflow ui`` on this machine, at ``port``."""
    if _is_server(tracking_uri):
        return tracking_uri.partition("?")[0].rstrip("/")
    return f"http://{UI_HOST}:{port}"


def experiment_link(tracking_uri: str, experiment_id: str, port: int = UI_PORT,
                    view: bool = True) -> str:
    """The address that opens the experiment on its runs table: in the saved ``RUNS_VIEW``
    (``save_runs_view``), or not ``view``: in ``RUNS_ORDER`` with the UI's columns."""
    opens = {"viewStateShareKey": RUNS_VIEW_ID} if view else RUNS_ORDER
    query = urlencode({**TRAINING, **opens}, quote_via=quote)
    return f"{ui_address(tracking_uri, port)}/#/experiments/{experiment_id}/runs?{query}"


def save_runs_view(client: MlflowClient, experiment: Experiment) -> None:
    """Saves ``RUNS_VIEW`` on the experiment, as the UI saves a view (an envelope naming it,
    its state as JSON text), unless it holds that view already."""
    created = experiment.creation_time or 0
    value = json.dumps({"name": _VIEW_NAME, "createdAt": created, "updatedAt": created,
                        "state": json.dumps(RUNS_VIEW)})
    if experiment.tags.get(_VIEW_TAG) != value:
        client.set_experiment_tag(experiment.experiment_id, _VIEW_TAG, value)


def ui_lines(tracking_uri: str, experiments: Sequence[str], port: int = UI_PORT,
             heading: str | None = None) -> str:
    """Where the experiments' runs are and how to open them: the ``mlflow ui`` command for a
    store (none for a tracking server, which serves the UI), then each experiment's link.
    ``heading`` names a campaign's experiments; one experiment is named on the first line."""
    ids, viewed = _experiment_ids(tracking_uri, experiments)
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
            link = experiment_link(tracking_uri, ids[name], port, name in viewed)
            lines.append(f"  {'open' if server else 'then open'} {link}" if single else
                         f"  {name}: {link}")
    if not server:
        lines.append(f"  (with mlflow ui --port N, put N for {port} in the "
                     f"link{'' if single else 's'})")
    return "\n".join(lines)


def _experiment_ids(tracking_uri: str, experiments: Sequence[str]
                    ) -> tuple[dict[str, str], set[str]]:
    """Each experiment's id, those the store does not hold (or cannot be asked for) left out,
    and those whose saved view is there (``save_runs_view``: one it cannot write, a store
    that refuses, is left out)."""
    ids, viewed = {}, set()
    try:
        client = make_client(tracking_uri)
        for name in experiments:
            experiment = client.get_experiment_by_name(name)
            if experiment is not None:
                ids[name] = experiment.experiment_id
                try:
                    save_runs_view(client, experiment)
                    viewed.add(name)
                except MlflowException:
                    pass
    except (PreforlError, MlflowException, OSError):
        pass
    return ids, viewed
