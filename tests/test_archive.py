"""tracking.archive: an experiment's runs written to a text file and recreated in another store
exactly (params, tags, every metric point, status, times, parent links), once."""

import json
import math

import pytest
from mlflow import MlflowClient
from mlflow.entities import Metric, Param
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

from preforl.errors import PreforlError
from tracking import schema
from tracking.archive import (
    archive_is_complete,
    archive_path,
    export_experiment,
    finished_trials,
    main,
    restore_experiment,
)
from tracking.mlflow_logger import experiment_id, make_client, search_all_runs
from tracking.results import load_runs


def _sweep_store(uri):
    """A sweep's record made by hand: a parent run, two finished trial runs (one logged a step
    twice, as a resumed trial does, and a NaN loss) and a failed one."""
    client = make_client(uri)
    exp = experiment_id(client, "sweep-x")
    client.set_experiment_tag(exp, "note", "made by hand")
    parent = client.create_run(exp, run_name="sweep-x", tags={schema.SWEEP: "sweep-x"},
                               start_time=1_000)
    client.log_param(parent.info.run_id, "suite", "metaworld")
    for i, status in enumerate(["FINISHED", "FINISHED", "FAILED"]):
        tags = {schema.TRIAL_KEY: f"trial-{i}", MLFLOW_PARENT_RUN_ID: parent.info.run_id,
                **schema.trial_tags(suite="metaworld", task="door-open", algo="preforl",
                                    ablation="none", seed=i, profile="quick", swept=["sigma"],
                                    git_commit="abc")}
        run = client.create_run(exp, run_name=f"trial-{i}", tags=tags, start_time=2_000 + i)
        rid = run.info.run_id
        client.log_batch(rid, params=[Param("sigma", f"0.0{i + 1}"), Param("k", "100")])
        points = [Metric(schema.SCORE, 10.0 * i + step, 5_000 + step, step) for step in (0, 10)]
        points += [Metric(schema.SCORE, 99.0, 4_000, 10),  # an older write of step 10
                   Metric("train/loss", math.nan if i == 1 else 0.5, 5_000, 10)]
        client.log_batch(rid, metrics=points)
        client.set_terminated(rid, status=status, end_time=9_000 + i)
    client.set_terminated(parent.info.run_id, status="FINISHED", end_time=9_999)
    return client


def _portable(path):
    """An archive's records with what a restore cannot keep (run ids) replaced by run names."""
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    names = {r["run_id"]: r["run_name"] for r in lines[1:]}
    for record in lines[1:]:
        record.pop("run_id")
        if MLFLOW_PARENT_RUN_ID in record["tags"]:
            record["tags"][MLFLOW_PARENT_RUN_ID] = names[record["tags"][MLFLOW_PARENT_RUN_ID]]
    return json.dumps(lines, sort_keys=True)


def test_an_exported_experiment_is_restored_exactly_once(tmp_path):
    source = _sweep_store(f"sqlite:///{tmp_path}/a.db")
    path = export_experiment(source, "sweep-x", tmp_path / "runs", complete=True)
    assert path == archive_path(tmp_path / "runs", "sweep-x") and archive_is_complete(path)
    header, *records = [json.loads(line) for line in path.read_text().splitlines()]
    assert header["experiment"] == "sweep-x" and header["tags"]["note"] == "made by hand"
    assert [r["run_name"] for r in records] == ["sweep-x", "trial-0", "trial-1", "trial-2"]
    # every point MLflow holds, the overwritten one too, so the restored store reads the same
    assert records[1]["metrics"][schema.SCORE] == [[0, 0.0, 5_000], [10, 10.0, 5_010],
                                                   [10, 99.0, 4_000]]
    assert math.isnan(records[2]["metrics"]["train/loss"][0][1])

    target = make_client(f"sqlite:///{tmp_path}/b.db")
    assert restore_experiment(target, path) == "sweep-x"
    assert restore_experiment(target, path) is None  # a second restore adds nothing
    again = export_experiment(target, "sweep-x", tmp_path / "again", complete=True)
    assert _portable(again) == _portable(path)

    restored = target.get_experiment_by_name("sweep-x")
    assert restored.tags[schema.EXPERIMENT_KIND] == schema.TRAINING_KIND
    runs = {r.info.run_name: r for r in target.search_runs([restored.experiment_id])}
    assert len(runs) == 4
    assert all(runs[f"trial-{i}"].data.tags[MLFLOW_PARENT_RUN_ID] == runs["sweep-x"].info.run_id
               for i in range(3))
    assert runs["trial-2"].info.status == "FAILED" and runs["trial-1"].info.end_time == 9_001

    def results(client):
        return [(r.task, r.seed, r.params, r.swept, r.score, r.curve)
                for r in sorted(load_runs(client, ["sweep-x"]).results, key=lambda r: r.seed)]

    # what the report reads: step 10's latest write (10.0 and 20.0, not the older 99.0)
    assert results(target) == results(source)
    assert [r[4] for r in results(target)] == [10.0, 20.0]


def test_a_sweep_caught_while_it_ran_restores_only_its_finished_trials(tmp_path):
    """Its other trials run again from the start, so their runs are not brought back."""
    source = _sweep_store(f"sqlite:///{tmp_path}/a.db")
    path = export_experiment(source, "sweep-x", tmp_path / "runs")  # complete=False
    assert not archive_is_complete(path)
    target = make_client(f"sqlite:///{tmp_path}/b.db")
    assert restore_experiment(target, path) == "sweep-x"
    runs = target.search_runs([target.get_experiment_by_name("sweep-x").experiment_id])
    assert sorted(r.info.run_name for r in runs) == ["sweep-x", "trial-0", "trial-1"]
    assert finished_trials(target, "sweep-x") == {"trial-0", "trial-1"}
    assert finished_trials(source, "sweep-x") == {"trial-0", "trial-1"}  # not the failed one
    assert finished_trials(target, "no-such-sweep") == set()


def test_a_deleted_run_is_left_out_of_the_archive_and_the_finished_trials(tmp_path):
    """A run the user deleted in the UI was discarded: a restore must not bring it back."""
    source = _sweep_store(f"sqlite:///{tmp_path}/a.db")
    exp = source.get_experiment_by_name("sweep-x").experiment_id
    trial_0 = next(r for r in search_all_runs(source, [exp]) if r.info.run_name == "trial-0")
    source.delete_run(trial_0.info.run_id)
    path = export_experiment(source, "sweep-x", tmp_path / "runs", complete=True)
    names = [json.loads(line)["run_name"] for line in path.read_text().splitlines()[1:]]
    assert names == ["sweep-x", "trial-1", "trial-2"]
    assert finished_trials(source, "sweep-x") == {"trial-1"}


def test_a_rewritten_archive_reads_again_only_the_histories_of_runs_not_ended_alike(
        tmp_path, monkeypatch):
    """A campaign rewrites a sweep's archive at every trial's end: the metric histories of runs
    that had ended (same status and end time) come from the file, the others from the store."""
    source = _sweep_store(f"sqlite:///{tmp_path}/a.db")
    first = export_experiment(source, "sweep-x", tmp_path / "runs").read_text()
    read = []
    history = source.get_metric_history
    monkeypatch.setattr(source, "get_metric_history",
                        lambda run_id, key: read.append(run_id) or history(run_id, key))
    path = export_experiment(source, "sweep-x", tmp_path / "runs", reuse=True)
    assert path.read_text() == first and read == []  # every run had ended: no history read
    exp = source.get_experiment_by_name("sweep-x").experiment_id
    runs = {r.info.run_name: r.info.run_id for r in search_all_runs(source, [exp])}
    source.update_run(runs["trial-0"], status="RUNNING")  # a resumed trial
    source.log_metric(runs["trial-0"], schema.SCORE, 55.0, timestamp=6_000, step=20)
    record = {json.loads(line)["run_name"]: json.loads(line) for line in
              export_experiment(source, "sweep-x", tmp_path / "runs",
                                reuse=True).read_text().splitlines()[1:]}
    assert sorted(read) == [runs["trial-0"]] * 2  # its two metrics, from the store
    assert record["trial-0"]["metrics"][schema.SCORE][-1] == [20, 55.0, 6_000]
    assert export_experiment(source, "sweep-x", tmp_path / "b").read_text() == \
        (tmp_path / "runs" / "sweep-x.jsonl").read_text()  # the same as a full export


def test_search_all_runs_reads_every_page_and_stops_at_a_limit(tmp_path, monkeypatch):
    client = _sweep_store(f"sqlite:///{tmp_path}/a.db")
    exp = client.get_experiment_by_name("sweep-x").experiment_id
    pages = []
    search = client.search_runs

    def one_per_page(ids, max_results, page_token=None):  # a server answering 1 run a page
        pages.append(page_token)
        return search(ids, max_results=1, page_token=page_token)

    monkeypatch.setattr(client, "search_runs", one_per_page)
    assert len({r.info.run_id for r in search_all_runs(client, [exp])}) == 4
    assert len(pages) == 4 and pages[0] is None
    pages.clear()
    assert len(search_all_runs(client, [exp], limit=2)) == 2 and len(pages) == 2


def test_restore_refuses_a_damaged_file_and_the_cli_says_so(tmp_path, capsys):
    _sweep_store(f"sqlite:///{tmp_path}/a.db")
    uri_b = f"sqlite:///{tmp_path}/b.db"
    assert main(["export", "--tracking-uri", f"sqlite:///{tmp_path}/a.db", "--complete",
                 "--experiment", "sweep-x", "--out", str(tmp_path / "runs")]) == 0
    path = tmp_path / "runs" / "sweep-x.jsonl"
    lines = path.read_text().splitlines()
    orphan = tmp_path / "orphan.jsonl"
    orphan.write_text("\n".join([lines[0], *lines[2:]]) + "\n")  # the parent run left out
    with pytest.raises(PreforlError, match="names a parent run .* the file does not hold"):
        restore_experiment(make_client(uri_b), orphan)
    (tmp_path / "junk.jsonl").write_text("not json\n")
    assert main(["restore", str(tmp_path / "junk.jsonl"), "--tracking-uri", uri_b]) == 2
    assert "not an archive of tracking.archive" in capsys.readouterr().err
    assert main(["export", "--tracking-uri", f"sqlite:///{tmp_path}/a.db",
                 "--experiment", "nope", "--out", str(tmp_path)]) == 2
    assert "no experiment 'nope'" in capsys.readouterr().err
    assert main(["restore", str(path), "--tracking-uri", uri_b]) == 0
    assert "restored sweep-x" in capsys.readouterr().out
    client = MlflowClient(uri_b)
    assert len(client.search_runs([client.get_experiment_by_name("sweep-x").experiment_id])) == 4
