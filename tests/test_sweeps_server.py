"""A sweep logging to a real ``mlflow server`` on 127.0.0.1 (runs, metrics, artifacts)."""

from mlflow import MlflowClient

from sweeps.run import main
from tests.conftest import sweep_runs
from tests.servers import mlflow_server  # noqa: F401  (fixture)
from tests.test_sweeps import LOCAL


def test_sweep_logs_to_a_tracking_server(local_ray, mlflow_server, tmp_path):  # noqa: F811
    uri = mlflow_server.uri
    assert main([*LOCAL, "--algos", "bc", "--seeds", "1", "--storage", str(tmp_path / "ray"),
                 "--tracking-uri", uri, "--experiment", "server"]) == 0
    client, _, kids = sweep_runs(uri, "server")
    assert len(kids) == 1 and kids[0].info.status == "FINISHED"
    run_id = kids[0].info.run_id
    assert [m.step for m in client.get_metric_history(run_id, "eval/score")] == [10, 20]
    assert [a.path for a in MlflowClient(uri).list_artifacts(run_id, "checkpoint")] == [
        "checkpoint/checkpoint.pt"]
    assert list(mlflow_server.artifacts.rglob("checkpoint.pt"))  # stored by the server
