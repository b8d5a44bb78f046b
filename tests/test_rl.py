"""The tasks as brax-style environments (:mod:`vicjax.sim.rl`): the same trajectories as the
rollouts, the reward as minus the paper's cost, the episode's end, bad input, and a few
iterations of brax's PPO (and SAC on the linear system)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax.cost import CostConfig, make_step_cost, trajectory_costs
from vicjax.sim import make_rl_env
from vicjax.sim.rl import RLEnv, State

N = 2  # trials


def _steps(env: RLEnv, policy, keys, steps: int):
    """``steps`` steps of a batch of trials reset with ``keys [N]`` under ``policy(obs) -> action``:
    the observations before each step and the states after it, stacked over time."""

    def run(keys):
        s = jax.vmap(env.reset)(keys)

        def one(s, _):
            nxt = jax.vmap(env.step)(s, jax.vmap(policy)(s.obs))
            return nxt, (s.obs, nxt)

        return jax.lax.scan(one, s, None, length=steps)[1]

    return jax.jit(run)(keys)


def _feedback(env, cond):
    """A deterministic policy of the environment's initial controller, and the same as a rollout's ``policy_fn``."""
    K, u0 = env.init_controller(cond)
    x0 = env.x0_mean(cond)
    policy = lambda x: K @ (x - x0) + u0  # noqa: E731
    return policy, lambda params, x, ft, t, eps: policy(x)


def _check_same_as_rollout(rl: RLEnv, key, rtol, atol):
    env, cond = rl.env, jax.tree.map(lambda a: a[0], rl.conditions)
    policy, policy_fn = _feedback(env, cond)
    samples = jax.jit(lambda k: env.rollout(policy_fn, None, k, N, cond, 0.0))(key)
    obs, states = _steps(rl, policy, jax.random.split(key, N), env.T)
    obs = jnp.swapaxes(obs, 0, 1)  # [N, T, dX]
    np.testing.assert_allclose(obs, samples.x, rtol=rtol, atol=atol)
    # the reward is minus the paper's step cost of the state before the step and the action applied
    cost = make_step_cost(CostConfig(), env.target_x_for(cond), env.point_index, env.T)
    np.testing.assert_allclose(-jnp.swapaxes(states.reward, 0, 1), trajectory_costs(cost, samples.x, samples.u),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(states.pipeline_state.t[:, 0], np.arange(1, env.T + 1))
    assert float(states.done[-1].min()) == 1.0  # the episode ends at T
    return samples, states


def test_linear_steps_give_the_rollouts_trajectories():
    rl = make_rl_env("linear", T=6, noise_std=1e-2)
    samples, states = _check_same_as_rollout(rl, jax.random.key(3), rtol=0, atol=1e-6)
    assert float(states.done[:-1].max()) == 0.0  # far from the goal: no success before T
    assert set(states.metrics) == {"success", "distance", "diverged"}
    assert float(states.metrics["diverged"].max()) == 0.0


@pytest.mark.parametrize("impl", ["jax", "native"])
def test_peg_steps_give_the_rollouts_trajectories(impl):
    rl = make_rl_env("peg", T=3, impl=impl, state="augmented")
    samples, states = _check_same_as_rollout(rl, jax.random.key(1), rtol=1e-5, atol=1e-5)
    assert rl.observation_size == 38 and rl.action_size == 6
    # the F/T reading in the observation is the filtered one the rollout's policy saw
    np.testing.assert_allclose(samples.x[..., 32:], samples.ft, atol=0)
    depth = -np.asarray(states.pipeline_state.tip[..., 2])
    np.testing.assert_allclose(states.metrics["depth"], depth, atol=1e-7)
    assert not bool(jnp.any(samples.success))


def test_reset_draws_the_conditions_and_is_deterministic():
    rl = make_rl_env("linear", T=4, plate_offsets=[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], x0_std=0.0)
    keys = jax.random.split(jax.random.key(0), 16)
    a, b = jax.vmap(rl.reset)(keys), jax.vmap(rl.reset)(keys)
    np.testing.assert_array_equal(a.obs, b.obs)
    starts = np.unique(np.round(np.asarray(a.obs[:, 0]), 6))
    np.testing.assert_allclose(sorted(starts), [0.2, 0.3], atol=1e-6)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown task 'bolt'"):
        make_rl_env("bolt")
    with pytest.raises(ValueError, match="plate_offsets"):
        make_rl_env("linear", plate_offsets=[0.1, 0.0, 0.0])
    rl = make_rl_env("linear", T=4)
    s = rl.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"expected shape \[3\]"):
        jax.jit(rl.step)(s, jnp.zeros(6))
    with pytest.raises(ValueError, match="not finite"):
        rl.step(s, jnp.array([0.0, jnp.nan, 0.0]))
    # under jit a non-finite action ends the episode, with finite numbers for the trainer
    bad = jax.jit(rl.step)(s, jnp.array([0.0, jnp.nan, 0.0]))
    assert float(bad.done) == 1.0 and float(bad.metrics["diverged"]) == 1.0
    assert bool(jnp.all(jnp.isfinite(bad.obs))) and float(bad.reward) == 0.0
    assert isinstance(s, State)


def test_action_scale_multiplies_the_action():
    scaled = make_rl_env("linear", T=4, action_scale=(2.0, 3.0, 4.0))
    raw = make_rl_env("linear", T=4)
    a = jnp.array([0.5, -1.0, 0.25])
    s1 = jax.jit(scaled.step)(scaled.reset(jax.random.key(0)), a)
    s2 = jax.jit(raw.step)(raw.reset(jax.random.key(0)), a * jnp.array([2.0, 3.0, 4.0]))
    np.testing.assert_array_equal(s1.obs, s2.obs)
    np.testing.assert_array_equal(s1.reward, s2.reward)
    with pytest.raises(ValueError, match="action_scale must be 3"):
        make_rl_env("linear", action_scale=(1.0, 1.0))


def test_success_ends_the_episode():
    rl = make_rl_env("linear", T=5, start=(0.0, 0.0, 0.0), x0_std=0.0, noise_std=0.0)
    s = jax.jit(rl.step)(rl.reset(jax.random.key(0)), jnp.zeros(3))
    assert float(s.done) == 1.0 and float(s.metrics["success"]) == 1.0 and int(s.pipeline_state.t) == 1


# ------------------------------------------------------------------------------ brax's trainers
def _ppo(env, **kw):
    pytest.importorskip("brax")
    from brax.training.agents.ppo import train as ppo

    from vicjax.sim.rl import brax_setup

    brax_setup()
    return ppo.train(env, episode_length=env.episode_length, num_envs=4, batch_size=4, num_minibatches=2,
                     unroll_length=env.episode_length, num_updates_per_batch=1, num_eval_envs=4, seed=0, **kw)


def _check_trained(env, make_policy, params, metrics):
    assert np.isfinite(metrics["eval/episode_reward"])
    assert 0.0 <= metrics["eval/episode_success"] <= 1.0
    assert metrics["eval/avg_episode_length"] <= env.episode_length
    act, _ = make_policy(params, deterministic=True)(jnp.zeros(env.observation_size), jax.random.key(0))
    assert act.shape == (env.action_size,) and bool(jnp.all(jnp.isfinite(act)))


def test_ppo_trains_on_the_linear_system():
    env = make_rl_env("linear", T=8)
    out = _ppo(env, num_timesteps=4 * 8 * 4, num_evals=2)
    _check_trained(env, *out)
    again = _ppo(env, num_timesteps=4 * 8 * 4, num_evals=2)  # same seed, same result
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), out[1], again[1]))


def test_sac_trains_on_the_linear_system():
    pytest.importorskip("brax")
    from brax.training.agents.sac import train as sac

    from vicjax.sim.rl import brax_setup

    brax_setup()
    env = make_rl_env("linear", T=8)
    out = sac.train(env, num_timesteps=160, episode_length=8, num_envs=4, batch_size=8, min_replay_size=32,
                    max_replay_size=512, grad_updates_per_step=1, num_evals=2, num_eval_envs=4, seed=0)
    _check_trained(env, *out)


def test_ppo_trains_with_the_replacement_of_device_put_replicated(monkeypatch):
    """brax_setup's own replacement, for a JAX without the deprecated function's implementation."""
    pytest.importorskip("brax")
    from jax._src import api

    from vicjax.sim import rl

    monkeypatch.delattr(api, "device_put_replicated")
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)
    rl.brax_setup()
    try:
        assert jax.device_put_replicated is rl._device_put_replicated
        env = make_rl_env("linear", T=8)
        _check_trained(env, *_ppo(env, num_timesteps=4 * 8 * 4, num_evals=2))
    finally:
        del jax.device_put_replicated  # the next brax_setup puts JAX's own back


def test_ppo_trains_on_peg():
    # MuJoCo's C engine compiles in seconds; the step is the same function on MJX's JAX backend
    # (test_peg_steps_give_the_rollouts_trajectories)
    env = make_rl_env("peg", T=2, impl="native")
    _check_trained(env, *_ppo(env, num_timesteps=4 * 2 * 2, num_evals=2))


def test_module_example_runs():
    import doctest

    from vicjax.sim import rl

    result = doctest.testmod(rl)
    assert result.attempted >= 5 and result.failed == 0
