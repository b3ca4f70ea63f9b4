"""A sweep on a two-node Ray cluster (``ray.cluster_utils.Cluster``) uses both nodes."""

from pathlib import Path

import pytest
from mlflow import MlflowClient

from sweeps.run import main
from tests.test_sweeps import TINY

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def two_nodes(tmp_path, monkeypatch):
    import ray
    from ray.cluster_utils import Cluster

    ray.shutdown()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    # Logical GPUs: Ray schedules them like real ones; torch finds no CUDA and trains on CPU.
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "num_gpus": 1})
    cluster.add_node(num_cpus=2, num_gpus=1)
    cluster.wait_for_nodes()
    yield cluster
    ray.shutdown()
    cluster.shutdown()


@pytest.mark.slow  # a two-node cluster started for one sweep
def test_trials_run_on_both_nodes_with_their_gpu_share(two_nodes, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert main([*TINY, "--algos", "preforl,bc", "--seeds", "2", "--address", two_nodes.address,
                 "--gpus-per-trial", "0.5",
                 "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                 "--experiment", "cluster"]) == 0
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("cluster").experiment_id],
                              "tags.trial_key != ''")
    assert len(runs) == 4 and all(r.info.status == "FINISHED" for r in runs)
    assert len({r.data.tags["node_id"] for r in runs}) == 2
    assert all(r.data.tags["gpu_ids"] in ("0", "1") for r in runs)  # each trial got a GPU
