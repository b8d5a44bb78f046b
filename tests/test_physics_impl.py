"""The physics backend of the environment (``make_env(..., impl=...)``, ``--physics``): validation,
the choice ``"auto"`` makes, the error of ``"warp"`` without MJX's Warp backend, the count of trials
that Warp's shared contact buffer must hold under enclosing ``jax.vmap`` transformations, and the
native and Warp backends' rollouts against the JAX backend's in free motion.

On an NVIDIA GPU the Warp backend is compared with the JAX backend in contact by
``python benchmarks/bench_mjx_backends.py --rollouts``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax import config as C
from vicjax.sim import env as env_mod
from vicjax.sim.env import IMPLS, MJXEnv, make_env, resolve_impl, warp_status


@pytest.mark.parametrize("bad", ["cuda", "JAX", None, ""])
def test_unknown_impl_is_refused_with_the_choices(bad):
    with pytest.raises(ValueError, match="impl must be one of 'auto', 'jax', 'warp', 'native'"):
        make_env("peg", impl=bad)
    with pytest.raises(ValueError, match="impl must be one of"):
        resolve_impl(bad)


def test_auto_is_jax_on_the_cpu_and_the_env_records_it():
    assert jax.default_backend() == "cpu"
    env = make_env("peg", T=1)
    assert env.impl == "jax"
    assert make_env("peg", T=1, impl="jax").impl == "jax"
    assert "impl" in {f.name for f in dataclasses.fields(MJXEnv)}
    assert IMPLS == ("auto", "jax", "warp", "native")


def test_warp_without_its_backend_says_what_to_install():
    ok, why = warp_status()
    assert not ok and why  # the CPU has no CUDA device, whatever is installed
    with pytest.raises(RuntimeError, match=r"impl='warp' needs MJX's Warp backend.*pip install \"vicjax\[warp\]\""):
        make_env("peg", T=1, impl="warp")


def test_auto_prefers_warp_unless_determinism_is_asked_for(monkeypatch):
    monkeypatch.setattr(env_mod, "warp_status", lambda: (True, None))
    monkeypatch.delenv("VICJAX_GPU_DETERMINISTIC", raising=False)
    assert resolve_impl("auto") == "warp"
    assert resolve_impl("jax") == "jax"
    for value, impl in (("1", "jax"), ("true", "jax"), ("0", "warp"), ("off", "warp")):
        monkeypatch.setenv("VICJAX_GPU_DETERMINISTIC", value)
        assert resolve_impl("auto") == impl, value
    monkeypatch.setattr(env_mod, "warp_status", lambda: (False, "warp-lang is not installed"))
    monkeypatch.delenv("VICJAX_GPU_DETERMINISTIC", raising=False)
    assert resolve_impl("auto") == "jax"


def test_enclosing_vmap_size_counts_every_batching_vmap():
    size = env_mod._enclosing_vmap_size
    x = jnp.zeros((3, 2))
    assert size(x) == 1
    assert jax.vmap(lambda a: jnp.asarray(size(a)))(x).tolist() == [3, 3, 3]
    # two levels, the leaves batched at one or both; an unbatched leaf adds nothing
    out = jax.vmap(lambda a, k: jax.vmap(lambda b: jnp.asarray(size(b, k, 1.0)))(a), in_axes=(0, 0))(
        jnp.zeros((4, 3)), jax.random.split(jax.random.key(0), 4))
    assert out.shape == (4, 3) and (out == 12).all()
    out = jax.vmap(lambda a: jax.vmap(lambda b: jnp.asarray(size(b)), in_axes=1)(a), in_axes=None, axis_size=5)(
        jnp.zeros((2, 7)))
    assert (out == 7).all()


@functools.lru_cache(maxsize=None)
def _nested_rollout(impl: str):
    """``(samples, info)`` of 2 keys x 2 trials of ``peg`` (3 control steps, 75 physics steps, free
    motion) under an enclosing ``jax.vmap``, at the mean action of a zero policy."""
    zero = lambda p, x, ft, t, eps: jnp.zeros(6)  # noqa: E731
    env = make_env("peg", T=3, impl=impl)
    assert env.impl == impl
    cond = env.default_condition()
    f = jax.jit(lambda k: jax.vmap(lambda kk: env.rollout_info(zero, None, kk, 2, cond, 0.0))(jax.random.split(k, 2)))
    return jax.device_get(f(jax.random.key(3))), jax.device_get(f(jax.random.key(3)))


def _assert_follows_jax(impl: str):
    (sj, ij), _ = _nested_rollout("jax")
    (so, io), (so2, _) = _nested_rollout(impl)
    assert so.x.shape == sj.x.shape == (2, 2, 3, 32)
    assert np.isfinite(so.x).all()
    assert abs(so.x - sj.x).max() < 1e-4
    assert abs(so.u - sj.u).max() < 1e-3
    assert abs(so.ft - sj.ft).max() < 1e-3  # N, N m: the filtered F/T reading
    assert (so.success == sj.success).all()
    assert abs(io.final_qpos - ij.final_qpos).max() < 1e-4
    assert abs(io.tip_local - ij.tip_local).max() < 1e-5  # m
    return so, so2


def test_native_rollouts_follow_the_jax_backend_and_repeat_bit_for_bit():
    """MuJoCo's C engine (``impl="native"``, one host callback per control step for all 4 trials of
    the nested batch) steps the same trials as MJX's JAX backend: in free motion the state agrees
    to 1e-4 in every entry; the same key gives the same bits."""
    so, so2 = _assert_follows_jax("native")
    assert so.x.tobytes() == so2.x.tobytes()


def test_physics_choices_agree_and_the_linear_system_has_none():
    assert C.PHYSICS == IMPLS
    assert C.job_config(task="peg", physics="native").env.physics == "native"
    with pytest.raises(ValueError, match="--physics must be one of auto, jax, warp, native"):
        C.job_config(physics="mjx")
    with pytest.raises(ValueError, match="the linear test system has no physics"):
        C.job_config(task="linear", physics="native")


def test_warp_rollouts_follow_the_jax_backend(monkeypatch):
    """MJX's Warp backend (here on Warp's CPU device, where ``warp-lang`` is installed) steps the same
    trials as the JAX backend, also under an enclosing ``jax.vmap`` (2 keys x 2 trials share one
    contact buffer): in free motion the state agrees to 1e-4 in every entry."""
    pytest.importorskip("warp", reason="needs the warp extra (pip install \"vicjax[warp]\")")
    monkeypatch.setattr(env_mod, "warp_status", lambda: (True, None))
    _assert_follows_jax("warp")


def test_native_constants_are_the_environments():
    from vicjax.sim import native

    assert native.POINT_OFFSET == env_mod.POINT_OFFSET
    assert (native.GRAVITY == env_mod.GRAVITY).all()


def test_native_marks_a_diverged_trial_with_nan():
    """A trial whose simulation blows up (here: joint velocities of 1e12 rad/s) comes back as NaN in
    every output, not reset to its start by MuJoCo; a healthy trial beside it is unaffected, and a
    trial that arrives non-finite stays NaN."""
    env = make_env("peg", T=2, impl="native")
    nat, t, cond = env._native, env.task, env.default_condition()
    pose = np.concatenate([t.mj_model.body_pos[t.work_body], t.mj_model.body_pos[t.held_body],
                           t.mj_model.body_quat[t.held_body]])
    good = np.zeros(nat.state_size)
    good[:t.mj_model.nq] = t.mj_model.qpos0
    good[list(t.qpos_adr)] = np.asarray(cond.q0)
    blown = good.copy()
    blown[t.mj_model.nq + np.asarray(t.dof_adr)] = 1e12
    S = np.stack([good, blown, np.full_like(good, np.nan)])
    out = nat.host_step(np.stack([pose] * 3), S, np.zeros((3, 6)), np.stack([np.asarray(cond.q_star)] * 3))
    for a in out:
        a = np.asarray(a).reshape(3, -1)
        assert np.isfinite(a[0]).all()
        assert np.isnan(a[1]).all() and np.isnan(a[2]).all()


@pytest.mark.parametrize("task,control", [("square", "joint_pd"), ("mesh", "torque")])
def test_native_follows_the_jax_backend_on_hinged_work_pieces_and_the_other_torque_laws(task, control):
    """The native backend's other paths: a work piece on its own hinge (square's shaft, mesh's
    mating gear, each started at its trial's angle) and the joint-PD and direct-torque laws. Two
    trials turn the arm's base joint in free motion for 3 control steps (joint PD: targets 0.05 rad
    past the start pose; torque: 1 N m): the state, the F/T reading and every entry of the final
    ``qpos`` (the work piece's hinge included) agree with MJX's JAX backend to 1e-4."""
    out = {}
    turn = jnp.zeros(7).at[0].set(0.05 if control == "joint_pd" else 1.0)
    policy = (lambda q0, x, ft, t, eps: q0 + turn) if control == "joint_pd" else (lambda q0, x, ft, t, eps: turn)
    for impl in ("jax", "native"):
        env = make_env(task, control=control, T=3, impl=impl)
        cond = env.default_condition()
        f = jax.jit(lambda k, env=env, cond=cond: env.rollout_info(policy, jnp.asarray(cond.q0), k, 2, cond, 0.0))
        out[impl] = jax.device_get(f(jax.random.key(11)))
    (sj, ij), (sn, i_n) = out["jax"], out["native"]
    assert sn.x.shape == sj.x.shape and np.isfinite(sn.x).all()
    assert (ij.min_dist > 0).all() and (i_n.min_dist > 0).all()  # free motion: nothing touches
    assert abs(sj.x[:, -1, 7]).max() > 0.01  # the base joint turns (rad/s)
    assert abs(sn.x - sj.x).max() < 1e-4
    assert abs(sn.ft - sj.ft).max() < 1e-3
    assert i_n.final_qpos.shape == ij.final_qpos.shape and ij.final_qpos.shape[-1] == env.task.mj_model.nq
    assert abs(i_n.final_qpos - ij.final_qpos).max() < 1e-4
    hinge = list(env.task.work_qpos_adr)
    assert hinge and abs(ij.final_qpos[:, hinge]).max() > 0  # the trials' own start angles, kept by both
