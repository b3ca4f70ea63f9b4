"""The minari suite (any local Minari dataset as the task), on tiny datasets made from real
gymnasium rollouts in a temp MINARI_DATASETS_PATH: D+ by the dataset's success infos
(``is_success``) or by return, training and evaluation in the env the dataset records, the
rule recorded by ``train``, by a sweep on local Ray and named by its report, and one line with
the fix for each dataset the suite cannot take."""

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from preforl import suites
from preforl.__main__ import main
from preforl.data import minari_any
from preforl.data.minari_store import write_dataset
from preforl.errors import ConfigError, DatasetError, SuiteError
from preforl.evaluate import EpisodeRecord
from tests.conftest import sweep_runs
from tests.minari_fixtures import random_policy, rollout, rollout_dataset

UPRIGHT = "PreforlTest/UprightPendulum-v0"
BY_INFOS = "test/upright/random-v0"  # infos["is_success"] in every episode
BY_RETURN = "test/pendulum/random-v0"  # no success infos: D+ by return
SEEDS = range(8)  # upright: seeds 1 and 6 swing the pole up (checked below), the others do not
TINY = ["--profile", "quick", "--set", "steps=6", "--set", "hidden=16,16", "--set",
        "batch_size=8", "--set", "k=10", "--set", "window=20", "--set", "log_every=3"]


class UprightPendulum(PendulumEnv):
    """Pendulum-v1 whose step infos say ``is_success`` (gymnasium-robotics' name, not
    ``success``) while the pole is upright (cos θ > 0.95)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "is_success": bool(obs[0] > 0.95)}


# a 'module:Class' entry point: the dataset stores the spec, so the env can be made again from
# it (Minari's recover_environment, Ray's workers)
gym.register(UPRIGHT, entry_point=f"{__name__}:UprightPendulum", max_episode_steps=30)


def upright(dataset_id=BY_INFOS, seeds=SEEDS):
    return rollout_dataset(dataset_id, UPRIGHT, seeds=list(seeds), info_keys=("is_success",))


def pendulum(dataset_id=BY_RETURN, seeds=SEEDS):
    return rollout_dataset(dataset_id, "Pendulum-v1", seeds=list(seeds), info_keys=())


def returns_of(records):
    return np.array([float(np.sum(r.rewards)) for r in records])


def write_rollouts(dataset_id, env_id, *, recorded_as, policy=None, seeds=range(4)):
    """Rollouts of ``env_id`` written as recorded in ``recorded_as`` (None: no env at all)."""
    env = gym.make(env_id)
    try:
        episodes = [rollout(env, policy or random_policy(env.action_space), s, 20, ())
                    for s in seeds]
        write_dataset(dataset_id, episodes, env_id=recorded_as, env_kwargs=None,
                      observation_space=env.observation_space, action_space=env.action_space,
                      description="test fixture")
    finally:
        env.close()


def train(task, tmp_path, *more):
    return main(["train", "--suite", "minari", "--task", task, *TINY, "--set", "eval_episodes=2",
                 *more, "--out", str(tmp_path / "run"), "--no-progress"])


def test_the_suite_takes_any_local_dataset_id(root, capsys):
    suite = suites.get_suite("minari")
    assert suite.tasks == () and suite.dataset_tasks and not suite.stop_on_success
    with pytest.raises(DatasetError, match="minari download test/upright/random-v0"):
        suite.check_task(BY_INFOS)
    upright()
    suite.check_task(BY_INFOS)  # on disk now
    with pytest.raises(SuiteError, match="no task list"):
        suite.listed_tasks()
    quick, paper = suite.config("quick"), suite.config("paper")
    assert (paper.k, paper.batch_size, paper.steps, paper.operators) == (100, 64, 15000, "action")
    assert quick.hidden == (256,) * 3 and paper.hidden == (1024,) * 3
    assert main(["suites"]) == 0
    assert "minari any: the id of a Minari dataset on this machine" in capsys.readouterr().out


def test_d_plus_by_the_success_infos(root):
    records = upright()
    expected = [bool(np.any(r.infos["is_success"])) for r in records]
    assert expected.count(True) == 2  # a mix: the rule splits the data
    data = minari_any.load(BY_INFOS, None)
    assert data.success.tolist() == expected
    assert data.success_rule == 'infos["is_success"] at any step'
    # evaluation reads info["success"]: the env reports is_success under that name too
    env = minari_any.env_factory(BY_INFOS, None, "")()
    env.reset(seed=1)
    info = env.step(np.zeros(1, np.float32))[-1]
    assert info["success"] == info["is_success"] and env.spec.id == UPRIGHT
    scored = [EpisodeRecord(0, -5.0, True, 30), EpisodeRecord(1, -1.0, False, 30)]
    assert minari_any.score(BY_INFOS, scored, None) == {
        "score": 50.0, "success_rate": 0.5, "return_mean": -3.0, "episodes": 2.0}


def test_d_plus_by_return_the_75th_percentile_or_success_return(root):
    returns = returns_of(pendulum())
    threshold = np.percentile(returns, 75)
    data = minari_any.load(BY_RETURN, None)
    assert data.success.tolist() == (returns > threshold).tolist() and data.success.sum() == 2
    assert data.success_rule == (f"return > {threshold:.6g} (the dataset's 75th-percentile "
                                 f"return)")
    cut = float(np.median(returns))
    data = minari_any.load(BY_RETURN, cut)
    assert data.success.tolist() == (returns > cut).tolist()
    assert data.success_rule == f"return > {cut:g} (success_return)"
    scored = [EpisodeRecord(0, cut + 1, False, 9), EpisodeRecord(1, cut, True, 9)]
    result = minari_any.score(BY_RETURN, scored, cut)  # strictly above; the env's info unused
    assert result["score"] == 50.0 and result["return_threshold"] == cut
    # set, success_return is chosen over a dataset's success infos
    upright_returns = returns_of(upright())
    cut = float(np.median(upright_returns))
    assert minari_any.load(BY_INFOS, cut).success.tolist() == (upright_returns > cut).tolist()
    # --set eval_env: that registered env, whatever the dataset records
    assert minari_any.env_factory(BY_RETURN, None, UPRIGHT)().spec.id == UPRIGHT


@pytest.mark.parametrize("make, task, rule", [
    (upright, BY_INFOS, 'infos["is_success"] at any step'),
    (pendulum, BY_RETURN, "(the dataset's 75th-percentile return)"),
])
def test_train_end_to_end_records_the_success_rule(root, tmp_path, capsys, make, task, rule):
    make()
    assert train(task, tmp_path) == 0
    assert rule in json.loads(capsys.readouterr().out)["success_rule"]  # said at the end
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["dataset_id"] == task and rule in result["success_rule"]
    assert result["steps"] == 6 and result["eval"]["episodes"] == 2
    assert 0 <= result["eval"]["score"] <= 100 and np.isfinite(result["eval"]["return_mean"])
    assert ("return_threshold" in result["eval"]) == (task == BY_RETURN)


def test_train_and_evaluate_with_success_return_and_eval_env(root, tmp_path, capsys):
    returns = returns_of(pendulum())
    cut = float(np.median(returns))
    assert train(BY_RETURN, tmp_path, "--set", f"success_return={cut}", "--set",
                 f"eval_env={UPRIGHT}") == 0
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["success_rule"] == f"return > {cut:g} (success_return)"
    assert result["eval"]["return_threshold"] == cut
    assert result["config"]["eval_env"] == UPRIGHT
    capsys.readouterr()
    # re-evaluated from its result.json: the same options, so the same threshold
    assert main(["evaluate", "--run", str(tmp_path / "run"), "--episodes", "2"]) == 0
    assert json.loads(capsys.readouterr().out)["return_threshold"] == cut


def _no_success(tmp_path):
    upright(seeds=[0, 2, 3, 4])  # the pole never up
    return [BY_INFOS], ['no successful trajectory under its D+ rule infos["is_success"] at any '
                        'step (0 of 4 episodes succeed), so D+ is empty', "--set success_return=X"]


def _no_failure(tmp_path):
    pendulum()
    return ([BY_RETURN, "--set", "success_return=-100000"],
            ["no failed trajectory under its D+ rule return > -100000 (success_return)",
             "so D- is empty", "pass another --set success_return=X"])


def _no_env(tmp_path):
    write_rollouts("test/anonymous/random-v0", "Pendulum-v1", recorded_as=None)
    return ["test/anonymous/random-v0"], ["records no environment to evaluate in",
                                          "pass --set eval_env=ENV_ID"]


def _env_not_makeable(tmp_path):
    """A dataset recorded in an env of a package this machine lacks (Minari makes the env when
    it writes a dataset, so the stored spec is edited after)."""
    write_rollouts("test/gone/random-v0", UPRIGHT, recorded_as=UPRIGHT)
    metadata = tmp_path / "datasets" / "test/gone/random-v0" / "data" / "metadata.json"
    metadata.write_text(metadata.read_text().replace(__name__, "no_such_package.envs"))
    return ["test/gone/random-v0"], [
        "the environment dataset 'test/gone/random-v0' records cannot be made here "
        "(ModuleNotFoundError", "pass --set eval_env=ENV_ID"]


def _discrete_actions(tmp_path):
    write_rollouts("test/cartpole/random-v0", "CartPole-v1", recorded_as="CartPole-v1",
                   policy=lambda obs, rng: int(rng.integers(2)))
    return ["test/cartpole/random-v0"], ["has the Discrete action space Discrete(2)",
                                         "Box observations and actions only"]


def _dict_observations(tmp_path):
    rollout_dataset("test/pointmaze/random-v0", "PointMaze_UMaze-v3", info_keys=("success",))
    return ["test/pointmaze/random-v0"], ["has the Dict observation space",
                                          "Box observations and actions only"]


def _eval_env_without_the_info(tmp_path):
    upright()
    return [BY_INFOS, "--set", "eval_env=Pendulum-v1"], [
        "eval_env 'Pendulum-v1' reports no info['is_success'] after a step",
        "--set success_return=X"]


def _eval_env_of_other_spaces(tmp_path):
    pendulum()
    return [BY_RETURN, "--set", "eval_env=MountainCarContinuous-v0"], [
        "eval_env 'MountainCarContinuous-v0' has the observation space", "pass another eval_env"]


@pytest.mark.parametrize("case", [
    lambda tmp_path: (["test/none-v0"], ["Minari dataset 'test/none-v0' is not on disk",
                                         "MINARI_DATASETS_PATH", "minari download test/none-v0"]),
    _no_success, _no_failure, _no_env, _env_not_makeable, _discrete_actions, _dict_observations,
    _eval_env_without_the_info, _eval_env_of_other_spaces,
], ids=["missing", "no-success", "no-failure", "no-env", "env-not-makeable", "discrete",
        "dict", "eval-env-without-info", "eval-env-spaces"])
def test_a_dataset_the_suite_cannot_take_gets_one_line(root, tmp_path, capsys, case):
    (task, *more), fragments = case(tmp_path)
    assert train(task, tmp_path, *more) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and all(f in err for f in fragments), err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_dataset_options_are_refused_on_the_other_suites(tmp_path, capsys):
    assert main(["train", "--suite", "metaworld", "--task", "door-open", "--set",
                 "success_return=1", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "success_return=1.0: for suite minari" in err and "drop it" in err


def test_a_sweep_refuses_bad_data_before_ray_starts(root, tmp_path, capsys):
    from sweeps.run import main as sweep

    pendulum()
    common = ["--suite", "minari", *TINY, "--storage", str(tmp_path / "ray"),
              "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]
    assert sweep(common) == 2
    assert "has no task list: name the dataset ids (--tasks" in capsys.readouterr().err
    assert sweep([*common, "--tasks", f"{BY_RETURN},test/none-v0"]) == 2
    assert "minari download test/none-v0" in capsys.readouterr().err
    assert sweep([*common, "--tasks", BY_RETURN, "--set", "success_return=-100000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "so D- is empty" in err
    assert not (tmp_path / "ray").exists()  # refused while planning, before any folder or Ray


def test_a_campaign_names_missing_datasets_of_minari(root, tmp_path):
    from sweeps.campaign import load_campaign

    path = tmp_path / "mine.toml"
    path.write_text('[[sweep]]\nname = "a"\nsuite = "minari"\ntasks = ["test/none-v0"]\n')
    with pytest.raises(ConfigError, match="sweep 'a': key tasks: Minari dataset 'test/none-v0' "
                                          "is not on disk"):
        load_campaign(str(path))
    pendulum()
    path.write_text(f'[[sweep]]\nname = "a"\nsuite = "minari"\ntasks = ["{BY_RETURN}"]\n')
    assert load_campaign(str(path)).sweeps[0].argv == ["--suite", "minari", "--tasks", BY_RETURN]


def test_a_sweep_and_its_report_name_each_datasets_rule(local_ray, tmp_path):
    """Both datasets in one sweep on local Ray (their envs made on Ray's workers from the
    stored specs), then ``python -m tracking.report``: D+ by infos for one, by return for the
    other, each named."""
    from sweeps.run import main as sweep
    from tracking.report import main as report

    upright()
    threshold = np.percentile(returns_of(pendulum()), 75)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert sweep(["--suite", "minari", "--tasks", f"{BY_INFOS},{BY_RETURN}", "--algos",
                  "preforl", "--seeds", "1", *TINY, "--eval-episodes", "2", "--num-cpus", "2",
                  "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                  "--experiment", "mx"]) == 0
    _, _, kids = sweep_runs(uri, "mx")
    rules = {run.data.tags["task"]: run.data.tags["success_rule"] for run in kids}
    assert rules == {BY_INFOS: 'infos["is_success"] at any step',
                     BY_RETURN: f"return > {threshold:.6g} (the dataset's 75th-percentile return)"}
    assert sorted(run.info.run_name for run in kids) == [
        "minari-test.pendulum.random-v0-preforl-seed0", "minari-test.upright.random-v0-preforl-seed0"]
    assert all(run.info.status == "FINISHED" and run.data.params["dataset_id"] in rules
               for run in kids)
    out = tmp_path / "report"
    assert report(["--tracking-uri", uri, "--experiment", "mx", "--out", str(out),
                   "--no-log"]) == 0
    markdown = (out / "report.md").read_text()
    assert (f"D+ (the successful trajectories) by dataset: minari `{BY_RETURN}`: "
            f"{rules[BY_RETURN]}; minari `{BY_INFOS}`: {rules[BY_INFOS]}.") in markdown
    assert "minari: success % under the dataset's D+ rule" in markdown
    assert (out / "figure3_minari.png").exists()  # a panel per dataset id, not a crash
