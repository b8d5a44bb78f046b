"""The environment contract ``vicjax.types.Env``: both environments implement it, with the shapes it states."""

from __future__ import annotations

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax.envs import LinearPointMass
from vicjax.types import Env, HasRolloutInfo, Samples

METHODS = ("default_condition", "make_condition", "x0_mean", "target_x_for", "init_controller", "rollout")


def _check_signatures(env, protocol, names):
    """Every method of ``protocol`` in ``names`` takes the protocol's parameters, by name and in order
    (an environment may add keyword parameters with defaults after them)."""
    for name in names:
        want = list(inspect.signature(getattr(protocol, name)).parameters.values())[1:]  # without self
        have = list(inspect.signature(getattr(env, name)).parameters.values())
        assert [p.name for p in have[: len(want)]] == [p.name for p in want], name
        for p, q in zip(have, want):
            assert (p.default is inspect.Parameter.empty) == (q.default is inspect.Parameter.empty), (name, p.name)
        assert all(p.default is not inspect.Parameter.empty for p in have[len(want):]), name


def _check_members(env):
    """The contract's members with the shapes and types its docstring states."""
    assert isinstance(env, Env)
    _check_signatures(env, Env, METHODS)
    assert all(isinstance(getattr(env, n), int) for n in ("T", "dX", "dU"))
    assert isinstance(env.dt_control, float) and env.dt_control > 0
    assert np.arange(env.dX)[env.point_index if isinstance(env.point_index, slice)
                             else np.asarray(env.point_index)].shape == (9,)
    assert env.action_std is None or len(env.action_std) == env.dU
    cond = env.default_condition()
    jax.tree.map(jnp.asarray, cond)  # a pytree of arrays
    assert jax.tree.structure(env.make_condition((0.01, 0.0, 0.0))) == jax.tree.structure(cond)
    assert np.shape(env.target_x) == (env.dX,)
    assert env.target_x_for(cond).shape == (env.dX,)
    np.testing.assert_allclose(np.asarray(env.target_x_for(cond)), np.asarray(env.target_x), atol=1e-6)
    assert env.x0_mean(cond).shape == (env.dX,)
    K0, u0 = env.init_controller(cond)
    assert K0.shape == (env.dU, env.dX) and u0.shape == (env.dU,)
    return cond


def test_linear_point_mass_implements_the_contract():
    env = LinearPointMass(T=6)
    cond = _check_members(env)
    assert not isinstance(env, HasRolloutInfo)
    # target_x_for vmaps over stacked conditions (as the train step calls it)
    conds = jnp.stack([cond, env.make_condition((0.1, 0.0, -0.1))])
    assert jax.vmap(env.target_x_for)(conds).shape == (2, env.dX)
    np.testing.assert_allclose(np.asarray(env.make_condition((0.1, 0.0, -0.1))), np.asarray(env.start) - [0.1, 0, -0.1],
                               rtol=1e-6)
    pol = lambda p, x, ft, t, eps: p @ x + eps  # noqa: E731
    s = jax.jit(lambda k: env.rollout(pol, jnp.zeros((3, 15)), k, 4, cond, noise_scale=0.5))(jax.random.key(0))
    assert isinstance(s, Samples)
    assert s.x.shape == (4, 6, 15) and s.u.shape == (4, 6, 3) and s.ft.shape == (4, 6, 6) and s.success.shape == (4,)


def test_linear_make_condition_rejects_a_bad_offset():
    with pytest.raises(ValueError, match="plate_offset must be 3 finite numbers"):
        LinearPointMass().make_condition((0.1, 0.2))


def test_an_environment_missing_a_member_is_not_an_env():
    @dataclasses.dataclass(frozen=True)
    class NoInit(LinearPointMass):
        init_controller = None  # type: ignore[assignment]

    class Bare:
        T, dX, dU, dt_control = 2, 15, 3, 0.05

        def rollout(self, policy_fn, params, key, num_samples, cond, noise_scale=1.0):
            raise NotImplementedError

    assert isinstance(LinearPointMass(), Env)
    assert not isinstance(NoInit(), Env)
    assert not isinstance(Bare(), Env)
    assert not isinstance(Bare(), HasRolloutInfo)


def test_mjx_env_implements_the_contract():
    from vicjax.sim import MJXEnv, RolloutInfo, make_env

    env = make_env("peg", T=4)
    assert isinstance(env, MJXEnv)
    _check_members(env)
    assert isinstance(env, HasRolloutInfo)
    _check_signatures(env, HasRolloutInfo, ("rollout_info",))
    assert set(RolloutInfo._fields) >= {"tip_local", "tilt_deg"}
    aug = make_env("peg", state="augmented", T=4)
    _check_members(aug)
