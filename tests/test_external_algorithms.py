"""Algorithms from outside the package (``preforl.algorithms``): a BC variant with a
hyperparameter of its own, in a package written to a temp folder and never installed, named by
its import path and by an entry point (a ``.dist-info`` folder on sys.path, as ``pip install``
leaves one), trained, swept on local Ray and logged to MLflow; every bad reference is refused
in one line before anything starts."""

import dataclasses
import hashlib
import importlib
import json
import sys
import tomllib

import pytest

from preforl import suites
from preforl.__main__ import main as preforl_main
from preforl.algorithms import get_algorithm, provenance
from preforl.config import TrainConfig
from preforl.errors import ConfigError
from sweeps.run import main as sweep_main
from tests.conftest import local_ray_session, make_toy_dataset, sweep_runs

PACKAGE = "preforl_ext_demo"
REFERENCE = f"{PACKAGE}.weighted:WeightedBc"
ENTRY_POINT = "weighted-bc"
WEIGHTED = '''"""A BC variant: the BC loss scaled by a hyperparameter of its own."""
from dataclasses import dataclass, field

from preforl.algorithms.bc import Bc
from preforl.errors import ConfigError


class WeightedBc(Bc):
    @dataclass(frozen=True)
    class Hyperparameters:
        weight: float = field(default=1.0, metadata={"help": "scale of the BC loss"})

        def __post_init__(self):
            if self.weight <= 0:
                raise ConfigError(f"weight must be > 0, got {self.weight}")

    def loss(self, terms, config):
        return config.algo_params.weight * terms.bc_loss


class NotAnAlgorithm:
    pass


class Clashing(Bc):
    @dataclass(frozen=True)
    class Hyperparameters:
        lr: float = 1.0
'''
PYPROJECT = f'''[project]
name = "preforl-ext-demo"
version = "0.1"

[project.entry-points."preforl.algorithms"]
{ENTRY_POINT} = "{REFERENCE}"
broken-bc = "{PACKAGE}.missing:Nope"
'''
# tiny runs: a few steps of a 16-unit MLP on short segments
TINY = ["steps=4", "hidden=16", "batch_size=4", "k=10", "window=20", "log_every=2"]


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    """The folder holding the package, and the ``.dist-info`` that installing it from its
    pyproject.toml would write, on sys.path for the module's tests."""
    folder = tmp_path_factory.mktemp("external")
    (folder / PACKAGE).mkdir()
    (folder / PACKAGE / "__init__.py").write_text("")
    (folder / PACKAGE / "weighted.py").write_text(WEIGHTED)
    (folder / PACKAGE / "broken.py").write_text('raise RuntimeError("boom")\n')
    (folder / "pyproject.toml").write_text(PYPROJECT)
    project = tomllib.loads(PYPROJECT)["project"]
    info = folder / f"{PACKAGE}-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\n"
                                   f"Version: {project['version']}\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in points.items())
        for group, points in project["entry-points"].items()))
    sys.path.insert(0, str(folder))
    importlib.invalidate_caches()
    yield folder
    sys.path.remove(str(folder))


@pytest.fixture
def toy_metaworld(monkeypatch):
    """The metaworld suite reading the toy dataset: a run needs no collection."""
    patched = dataclasses.replace(suites.get_suite("metaworld"), collect=None,
                                  load_dataset=lambda task, seed: make_toy_dataset())
    monkeypatch.setitem(suites.LOADED, "metaworld", patched)


def train(algo, *options, out=None):
    return ["train", "--suite", "metaworld", "--task", "button-press", "--profile", "quick",
            "--algo", algo, "--no-progress", *options, *(["--out", str(out)] if out else [])]


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def test_train_by_import_path_with_its_own_hyperparameter(package, toy_metaworld, tmp_path,
                                                          capsys):
    out = tmp_path / "run"
    assert preforl_main(train(REFERENCE, "--set", *TINY, "weight=0.5", "eval_episodes=0",
                              out=out)) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["config"]["weight"] == 0.5 and result["config"]["algo"] == REFERENCE
    assert result["algo_path"] == REFERENCE
    assert result["algo_digest"] == digest(package / PACKAGE / "weighted.py")
    # the loss the trainer minimised is the algorithm's: weight x BC
    points = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [p["step"] for p in points] == [2, 4]
    for point in points:
        assert point["train/loss"] == pytest.approx(0.5 * point["train/bc_loss"])
    # the saved run is evaluated again with its own hyperparameter read back from result.json
    assert TrainConfig.from_values(result["config"]).algo_params.weight == 0.5


def test_its_hyperparameters_are_documented_by_train_help(package, capsys):
    with pytest.raises(SystemExit):
        preforl_main(["train", "--algo", REFERENCE, "--help"])
    text = capsys.readouterr().out
    assert f"hyperparameters of --algo {REFERENCE}, for --set:" in text
    assert "  weight           scale of the BC loss (float, default 1.0)" in text
    with pytest.raises(SystemExit):
        preforl_main(["train", "--help"])
    assert "train --algo NAME --help lists them" in capsys.readouterr().out


@pytest.mark.parametrize("assignment, fragment", [
    ("weight=heavy", "weight='heavy' is not a valid float"),
    ("weight=-1", "weight must be > 0, got -1.0"),
    ("wieght=1", "unknown hyperparameter wieght; valid names: algo, sigma,"),
])
def test_its_hyperparameters_are_checked(package, capsys, assignment, fragment):
    assert preforl_main(train(REFERENCE, "--set", assignment)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err, err
    if assignment.startswith("wieght"):  # the algorithm's own names listed after TrainConfig's
        assert err.rstrip().split(", ")[-1] == "weight", err


def test_an_installed_entry_point_resolves_by_name(package, capsys):
    algorithm = get_algorithm(ENTRY_POINT)
    assert type(algorithm).__qualname__ == "WeightedBc"
    config = TrainConfig.from_values({"algo": ENTRY_POINT, "weight": "2"})
    assert config.algo_params.weight == 2.0 and config.to_params()["weight"] == 2.0
    assert provenance(ENTRY_POINT) == {"algo_path": REFERENCE,
                                       "algo_digest": digest(package / PACKAGE / "weighted.py")}
    with pytest.raises(SystemExit):
        preforl_main(["train", "--algo", ENTRY_POINT, "--help"])
    assert "scale of the BC loss (float, default 1.0)" in capsys.readouterr().out


def test_a_config_built_directly_takes_the_algorithms_defaults(package):
    config = TrainConfig(algo=REFERENCE)
    assert config.algo_params.weight == 1.0 and config.replace(lr=1e-3).algo_params.weight == 1.0
    with pytest.raises(ConfigError, match="algo bc declares no hyperparameters of its own"):
        config.replace(algo="bc")


BAD_REFERENCES = [
    ("nosuch_pkg_zz.algo:Algo", ["algo 'nosuch_pkg_zz.algo:Algo': no module named "
                                 "'nosuch_pkg_zz'", "PYTHONPATH"]),
    (f"{PACKAGE}.weighted:Missing", [f"module {PACKAGE}.weighted has no Missing",
                                     "the Algorithm subclasses it defines: Clashing, WeightedBc"]),
    (f"{PACKAGE}.weighted:NotAnAlgorithm", ["is the class NotAnAlgorithm, not a subclass of "
                                            "preforl.algorithms.Algorithm", "derive"]),
    (f"{PACKAGE}.broken:Algo", [f"importing {PACKAGE}.broken raised RuntimeError: boom",
                                "fix the module"]),
    (f"{PACKAGE}.weighted:Clashing", ["Clashing.Hyperparameters declares lr, which "
                                      "TrainConfig has already", "rename"]),
    ("broken-bc", [f"the entry point broken-bc = {PACKAGE}.missing:Nope", "cannot be loaded",
                   "ModuleNotFoundError", "reinstall preforl-ext-demo"]),
    ("weighted", ["unknown algo weighted; valid: preforl, bc, cpl, an installed algorithm's "
                  f"entry-point name (group preforl.algorithms: broken-bc, {ENTRY_POINT})",
                  "MODULE:CLASS"]),
]


@pytest.mark.parametrize("reference, fragments", BAD_REFERENCES)
def test_a_bad_reference_is_one_line_before_training(package, monkeypatch, tmp_path, capsys,
                                                     reference, fragments):
    def no_data(task, seed):
        raise AssertionError("a dataset was loaded")

    patched = dataclasses.replace(suites.get_suite("metaworld"), load_dataset=no_data, collect=None)
    monkeypatch.setitem(suites.LOADED, "metaworld", patched)
    assert preforl_main(train(reference, out=tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("reference, fragments", BAD_REFERENCES[:3])
def test_a_bad_reference_is_one_line_before_ray_starts(package, monkeypatch, tmp_path, capsys,
                                                       reference, fragments):
    import sweeps.run

    def no_ray(*args):
        raise AssertionError("Ray was started")

    monkeypatch.setattr(sweeps.run, "start_ray", no_ray)
    campaign = tmp_path / "ext.toml"
    campaign.write_text(f'[[sweep]]\nname = "ext"\nsuite = "metaworld"\nprofile = "quick"\n'
                        f'algos = ["bc", "{reference}"]\n')
    for argv, prefix in (
            (["--suite", "metaworld", "--profile", "quick", "--algos", f"bc,{reference}"], ""),
            (["--campaign", str(campaign)], f"{campaign}: sweep 'ext': ")):
        assert sweep_main([*argv, "--storage", str(tmp_path / "ray")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {prefix}") and err.count("\n") == 1, err
        for fragment in fragments:
            assert fragment in err, err


# -- swept on local Ray ------------------------------------------------------------------------
DRIVER_ONLY = "preforl_driver_only"


@pytest.fixture(scope="module")
def ray_with_package(package, tmp_path_factory):
    """Local Ray whose workers import the package (its folder on their PYTHONPATH), and a
    second package only this driver imports (on its sys.path alone), as a package installed on
    the head node of a cluster but not on its workers."""
    elsewhere = tmp_path_factory.mktemp("driver-only")
    (elsewhere / f"{DRIVER_ONLY}.py").write_text(
        "from preforl.algorithms.bc import Bc\n\n\nclass DriverOnlyBc(Bc):\n    pass\n")
    sys.path.insert(0, str(elsewhere))
    importlib.invalidate_caches()
    with local_ray_session(tmp_path_factory.mktemp("datasets"), package):
        yield
    sys.path.remove(str(elsewhere))


SWEEP = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick", "--seeds", "1",
         "--set", *TINY, "eval_every=0", "--eval-episodes", "1", "--num-cpus", "2"]


def test_a_sweep_over_its_own_hyperparameter_logs_it_with_the_algorithms_path_and_digest(
        package, ray_with_package, tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert sweep_main([*SWEEP, "--algos", REFERENCE, "--grid", "weight=0.5,1", "--storage",
                       str(tmp_path / "ray"), "--tracking-uri", uri, "--experiment", "ext"]) == 0
    assert f"| button-press | {REFERENCE} | weight=0.5 |" in capsys.readouterr().out
    client, _, kids = sweep_runs(uri, "ext")
    assert sorted(r.info.run_name for r in kids) == [
        f"metaworld-button-press-{REFERENCE}-weight={w}-seed0" for w in ("0.5", "1")]
    for run in kids:
        assert run.info.status == "FINISHED"
        tags, params = run.data.tags, run.data.params
        assert tags["algo"] == REFERENCE and tags["swept"] == "weight"
        assert tags["algo_path"] == REFERENCE
        assert tags["algo_digest"] == digest(package / PACKAGE / "weighted.py")
        weight = float(params["weight"])
        assert params["weight"] in ("0.5", "1.0") and params["algo"] == REFERENCE
        loss, bc = ({m.step: m.value for m in client.get_metric_history(run.info.run_id, key)}
                    for key in ("train/loss", "train/bc_loss"))
        assert sorted(loss) == [2, 4]  # each trial minimised its own weight x BC
        assert all(loss[step] == pytest.approx(weight * bc[step]) for step in loss)


def test_a_worker_that_cannot_import_the_algorithm_says_to_install_it_on_every_node(
        ray_with_package, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert sweep_main([*SWEEP, "--algos", f"{DRIVER_ONLY}:DriverOnlyBc", "--max-failures", "0",
                       "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                       "--experiment", "driver-only"]) != 0
    _, _, (run,) = sweep_runs(uri, "driver-only")
    assert run.info.status == "FAILED"
    error = run.data.tags["error"]
    assert f"no module named '{DRIVER_ONLY}'" in error, error
    assert "on a cluster, the algorithm's package must be installed on every node" in error, error


def test_a_grid_over_one_algos_own_name_runs_the_others_once_as_its_baseline(
        package, toy_metaworld):
    """``--algos REF,bc --grid weight=0.5,1 --set weight=...``: the weighted BC at each value,
    plain BC once a seed (it has no weight); a name no algo takes is still refused."""
    from sweeps.space import expand_trials

    def trials(algos, grids, overrides=None):
        return expand_trials(suites.get_suite("metaworld"), tasks=["button-press"], algos=algos,
                             seeds=2, profile="quick", ablation="none",
                             overrides=overrides or {}, grids=grids)

    expanded = trials([REFERENCE, "bc"], {"weight": (0.5, 1.0)})
    assert [(t.algo, t.swept, t.seed) for t in expanded] == [
        (REFERENCE, {"weight": 0.5}, 0), ("bc", {}, 0), (REFERENCE, {"weight": 1.0}, 0),
        (REFERENCE, {"weight": 0.5}, 1), ("bc", {}, 1), (REFERENCE, {"weight": 1.0}, 1)]
    assert "weight" not in expanded[1].values and expanded[1].key.endswith("-bc-seed0")
    from sweeps.live import LiveView

    view = LiveView(expanded, {t.key: 4 for t in expanded})  # the baseline's weight: "-"
    assert [view.fixed[t.key][2] for t in expanded[:3]] == ["0.5", "-", "1.0"]
    fixed = trials([REFERENCE, "bc"], {"sigma": (0.01, 0.1)}, {"weight": "0.25"})
    assert {t.values.get("weight") for t in fixed if t.algo == REFERENCE} == {"0.25"}
    assert all("weight" not in t.values for t in fixed if t.algo == "bc")
    with pytest.raises(ConfigError, match="unknown hyperparameter weight"):
        trials(["bc", "preforl"], {"weight": (0.5, 1.0)})
