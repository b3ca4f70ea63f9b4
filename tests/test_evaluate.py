"""Evaluation in the training precision (bf16 weights for a wide MLP where oneDNN has bf16
kernels, fp32 everywhere else), the envs kept between evaluation jobs, and the policy on a GPU."""

import functools
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from preforl import env_pool, evaluate, inference
from preforl.evaluate import EvalJob, LocalExecutor, PolicySnapshot, evaluate_policy, run_episodes
from preforl.inference import PackedBf16Layer, PackedFp32Layer, RowMajorLayer, inference_layout
from preforl.policy import MLPPolicy
from tests.conftest import assert_matches_one_env_loop


def make_policy(obs_dim=17, act_dim=6):
    torch.manual_seed(0)
    return MLPPolicy(obs_dim, act_dim, (1024, 1024, 1024), kind="fixed_var",
                     action_low=-2 * torch.ones(act_dim), action_high=torch.ones(act_dim))


def needs_bf16_kernels():
    if not inference.bf16_kernels_available():
        pytest.skip("this CPU's oneDNN has no bf16 kernels (bf16 evaluation runs fp32)")


def test_bf16_layout_casts_only_the_mlp_and_stays_close_to_fp32():
    needs_bf16_kernels()
    snapshot = PolicySnapshot.of(make_policy())
    fp32 = inference_layout(snapshot.build(), "fp32", 50)
    bf16 = inference_layout(snapshot.build(), "bf16", 50)
    assert bf16.net.bf16 and not fp32.net.bf16
    assert all(isinstance(layer, PackedBf16Layer) for layer in bf16.net.layers)
    assert [layer.activation for layer in bf16.net.layers] == ["relu"] * 3 + ["none"]
    wide = PackedFp32Layer if torch.backends.mkl.is_available() else RowMajorLayer
    assert [type(layer) for layer in fp32.net.layers] == [RowMajorLayer, wide, wide,
                                                          RowMajorLayer]
    assert bf16.action_center.dtype == torch.float32
    obs = torch.randn(50, 17)
    with torch.no_grad():
        reference = make_policy().double().act(obs.double())  # float64, original layout
        a32, a16 = fp32.act(obs), bf16.act(obs)
    assert a16.dtype == torch.float32
    torch.testing.assert_close(a32.double(), reference, rtol=0, atol=1e-5)
    gap = (a16.double() - reference).abs().max().item()
    assert 0 < gap < 0.03 * 3  # bf16 moved the actions, by a few % of the range (3) at most


def test_prepacked_bf16_layers_compute_the_plain_bf16_linears():
    needs_bf16_kernels()
    policy = make_policy()
    bf16 = inference_layout(PolicySnapshot.of(policy).build(), "bf16", 50)
    linears = [layer for layer in policy.net if isinstance(layer, torch.nn.Linear)]
    for rows in (1, 7, 50, 64):  # the layout was picked for 50 rows; any count works
        obs = torch.randn(rows, 17)
        with torch.no_grad():
            x = obs.bfloat16()  # the same chain with plain bf16 weights, one Linear at a time
            for index, layer in enumerate(linears):
                x = F.linear(x, layer.weight.bfloat16(), layer.bias.bfloat16())
                x = torch.relu(x) if index < len(linears) - 1 else x
            expected = policy.action_center + policy.action_half_range * torch.tanh(x.float())
            torch.testing.assert_close(bf16.act(obs), expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("layer_kind", [PackedFp32Layer, RowMajorLayer])
def test_fp32_layers_compute_the_linear_at_any_row_count(layer_kind):
    if layer_kind is PackedFp32Layer and not torch.backends.mkl.is_available():
        pytest.skip("no MKL in this torch build (wide fp32 layers are row-major)")
    torch.manual_seed(0)
    linear = torch.nn.Linear(1024, 512)
    weight, bias = linear.weight.detach(), linear.bias.detach()
    layer = (layer_kind(weight, bias, 50, relu=True) if layer_kind is PackedFp32Layer
             else layer_kind(weight, bias, relu=True))
    for rows in (1, 7, 50, 64):  # a packed layout was picked for 50 rows
        x = torch.randn(rows, 1024)
        expected = torch.relu(F.linear(x.double(), weight.double(), bias.double()))
        torch.testing.assert_close(layer(x).double(), expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("case", ["narrow", "no-bf16-kernels"])
def test_bf16_evaluation_runs_fp32_where_bf16_is_not_faster(case, monkeypatch):
    """Below 512x512 weights a layer (or without oneDNN bf16 kernels) bf16 evaluation runs the
    fp32 layout, whose actions are the float64 reference's."""
    if case == "narrow":
        torch.manual_seed(0)
        policy = MLPPolicy(17, 6, (256, 256, 256), kind="fixed_var",
                           action_low=-2 * torch.ones(6), action_high=torch.ones(6))
    else:
        monkeypatch.setattr(inference, "bf16_kernels_available", lambda: False)
        policy = make_policy()
    evaluated = inference_layout(PolicySnapshot.of(policy).build(), "bf16", 50)
    assert not evaluated.net.bf16
    obs = torch.randn(50, 17)
    with torch.no_grad():
        reference = policy.double().act(obs.double())
        torch.testing.assert_close(evaluated.act(obs).double(), reference, rtol=0, atol=1e-5)


def pendulum():
    return gym.make("Pendulum-v1")


class EndsBySeed(gym.Wrapper):
    """Pendulum whose episode lasts 20 to 32 steps, by its reset seed: the envs of a job finish
    at different steps, so its batch would shrink."""

    def reset(self, *, seed=None, options=None):
        self.left = 20 + (seed or 0) % 13
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.left -= 1
        return obs, reward, terminated, truncated or self.left <= 0, info


def pendulum_ending_by_seed():
    return EndsBySeed(gym.make("Pendulum-v1"))


@pytest.mark.parametrize("hidden", [(16, 16), (1024, 1024, 1024)])
def test_evaluation_does_not_depend_on_how_its_episodes_are_split_into_jobs(hidden):
    """--eval-workers N splits an evaluation into 1 + N jobs: every split plays the episodes
    bit for bit alike (fp32), though its jobs' batches differ (a 1-seed job, envs finishing)."""
    torch.manual_seed(0)
    policy = MLPPolicy(3, 1, hidden, kind="fixed_var", action_low=-2 * torch.ones(1),
                       action_high=2 * torch.ones(1))
    seeds = list(range(1_000_000, 1_000_007))
    played = {jobs: evaluate_policy(policy, pendulum_ending_by_seed, seeds, jobs=jobs,
                                    num_envs=3, executor=LocalExecutor())
              for jobs in (1, 2, 3, 7)}
    assert [r.length for r in played[1]] == [20 + s % 13 for s in seeds]
    for jobs, records in played.items():
        assert records == played[1], f"{jobs} jobs"
    env_pool.close_idle_envs()


def test_bf16_vectorised_evaluation_matches_the_one_env_loop():
    needs_bf16_kernels()
    records = assert_matches_one_env_loop(pendulum, 3, 1, list(range(1_000_000, 1_000_004)),
                                          precision="bf16", num_envs=3, hidden=(512, 512))
    assert all(r.length == 200 for r in records)


def test_bf16_evaluation_is_deterministic():
    needs_bf16_kernels()
    job = EvalJob(pendulum, PolicySnapshot.of(make_policy(3, 1)), (1_000_000, 1_000_001),
                  num_envs=2, precision="bf16")
    first, again = run_episodes(job), run_episodes(job)
    assert [r.episode_return for r in first] == [r.episode_return for r in again]
    assert np.isfinite([r.episode_return for r in first]).all()


@pytest.fixture
def empty_pool():
    """No envs kept from earlier jobs, none recorded as closed; the pool emptied afterwards."""
    env_pool.close_idle_envs()
    Recorded.closed.clear()
    yield
    env_pool.close_idle_envs()


BUILT: list[str] = []  # the envs short_episodes built, by name


def short_episodes(name: str, steps: int = 40) -> gym.Env:
    """The env ``name`` (one of each suite's kind) cut to ``steps``, so that a reused env was
    left mid-episode by its last job."""
    from preforl.data import d4rl, maze2d, metaworld

    BUILT.append(name)
    if name == "metaworld":
        env = metaworld.make_env("door-open")
    elif name == "maze2d":
        env = maze2d.make_eval_env("umaze")
    else:
        env = d4rl.make_env(gym.spec(name).to_json())
    return gym.wrappers.TimeLimit(env, steps)


def small_policy(env: gym.Env) -> PolicySnapshot:
    torch.manual_seed(0)
    space = env.action_space
    return PolicySnapshot.of(MLPPolicy(env.observation_space.shape[0], space.shape[0], (64, 64),
                                       kind="fixed_var", action_low=torch.as_tensor(space.low),
                                       action_high=torch.as_tensor(space.high)))


@pytest.mark.parametrize("name", ["Pendulum-v1", "HalfCheetah-v5", "AdroitHandDoor-v1",
                                  "AntMaze_UMaze-v4", "maze2d", "metaworld"])
def test_reused_envs_play_the_episodes_new_envs_play(name, empty_pool):
    make_env = functools.partial(short_episodes, name)
    probe = make_env()
    policy = small_policy(probe)
    probe.close()
    BUILT.clear()
    first = EvalJob(make_env, policy, (11, 12, 13), num_envs=2)
    second = EvalJob(make_env, policy, (21, 22, 23, 24, 25), num_envs=3)
    run_episodes(first)
    reused = run_episodes(second)  # two envs from the first job, one new
    assert BUILT == [name] * 3
    env_pool.close_idle_envs()
    fresh = run_episodes(second)
    assert BUILT == [name] * 6
    assert reused == fresh  # the same returns, lengths and successes, bit for bit
    assert {r.length for r in fresh} == {40}


class Recorded(gym.Wrapper):
    """Records each close in ``Recorded.closed``."""

    closed: list[bool] = []

    def close(self):
        Recorded.closed.append(True)
        super().close()


class Broken(Recorded):
    """An env whose third step fails."""

    def step(self, action):
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps == 3:
            raise RuntimeError("the simulator diverged")
        return self.env.step(action)


def broken_pendulum():
    return Broken(gym.make("Pendulum-v1"))


def test_a_failed_job_closes_its_envs_and_pools_none(empty_pool):
    job = EvalJob(broken_pendulum, PolicySnapshot.of(make_policy(3, 1)), (1, 2), num_envs=2)
    with pytest.raises(RuntimeError, match="diverged"):
        run_episodes(job)
    assert Recorded.closed == [True, True] and not env_pool.idle_env_keys()


FACTORY_CALLS: list[int] = []


def pendulum_then_failure():
    """Builds a Pendulum, then fails on the next build."""
    FACTORY_CALLS.append(1)
    if len(FACTORY_CALLS) == 2:
        raise RuntimeError("no licence for a second simulator")
    return Broken(gym.make("Pendulum-v1"))


def test_a_factory_failing_mid_build_closes_the_envs_it_built(empty_pool):
    FACTORY_CALLS.clear()
    job = EvalJob(pendulum_then_failure, PolicySnapshot.of(make_policy(3, 1)), (1, 2), num_envs=2)
    with pytest.raises(RuntimeError, match="licence"):
        run_episodes(job)
    assert Recorded.closed == [True] and not env_pool.idle_env_keys()


class Rendering(Recorded):
    """An env that renders frames (as image observations do)."""

    render_mode = "rgb_array"


def rendering_pendulum():
    return Rendering(gym.make("Pendulum-v1"))


def test_envs_that_render_are_closed_not_kept(empty_pool):
    job = EvalJob(rendering_pendulum, PolicySnapshot.of(make_policy(3, 1)), (1,), num_envs=1)
    assert run_episodes(job)[0].length == 200
    assert Recorded.closed == [True] and not env_pool.idle_env_keys()


def test_the_pool_keeps_the_most_recent_factories_and_skips_unpicklable_ones(empty_pool):
    policy = PolicySnapshot.of(make_policy(3, 1))
    factories = [functools.partial(short_episodes, "Pendulum-v1", steps) for steps in (5, 6, 7)]
    for make_env in factories:
        run_episodes(EvalJob(make_env, policy, (1,), num_envs=1))
    kept = [pickle.loads(key) for key in env_pool.idle_env_keys()]
    assert [f.args for f in kept] == [f.args for f in factories[-env_pool.POOLED_FACTORIES:]]
    local = lambda: gym.make("Pendulum-v1")  # noqa: E731  (a lambda does not pickle)
    records = run_episodes(EvalJob(local, policy, (1,), num_envs=1))
    assert records[0].length == 200 and len(env_pool.idle_env_keys()) == env_pool.POOLED_FACTORIES
    env_pool.close_idle_envs()
    assert not env_pool.idle_env_keys()


def test_in_process_evaluation_sends_its_device_with_every_job(monkeypatch):
    from preforl import run
    from preforl.evaluate import LocalExecutor
    from preforl.suites import get_suite

    jobs = []

    def record(job):  # plays nothing: every episode return 0, length 1
        jobs.append(job)
        return [evaluate.EpisodeRecord(seed, 0.0, False, 1) for seed in job.seeds]

    monkeypatch.setattr(evaluate, "run_episodes", record)
    suite = get_suite("metaworld")
    config = suite.config("quick", eval_episodes=4)
    scores = run.evaluator(suite, "door-open", config, LocalExecutor(torch.device("cuda", 1)),
                           jobs=2)(make_policy(39, 4))
    assert [job.device for job in jobs] == ["cuda:1", "cuda:1"]
    assert sum(len(job.seeds) for job in jobs) == 4 and "score" in scores


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision, tolerance", [("fp32", 1e-4), ("bf16", 2e-2)])
def test_evaluation_on_a_gpu_plays_the_episodes_of_the_cpu(precision, tolerance, empty_pool):
    policy = PolicySnapshot.of(make_policy(3, 1))
    seeds = tuple(range(1_000_000, 1_000_006))
    on_cpu = run_episodes(EvalJob(pendulum, policy, seeds, num_envs=3, precision=precision))
    on_gpu = run_episodes(EvalJob(pendulum, policy, seeds, num_envs=3, precision=precision,
                                  device="cuda"))
    assert [(r.seed, r.length) for r in on_gpu] == [(r.seed, r.length) for r in on_cpu]
    np.testing.assert_allclose([r.episode_return for r in on_gpu],
                               [r.episode_return for r in on_cpu], rtol=tolerance)
