"""The two reset protocols (``MJXEnv(protocol=...)``, ``--protocol``): the work piece's start angles
each draws, and their validation."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax import config as C
from vicjax.sim import PROTOCOLS, MJXEnv, make_env
from vicjax.sim.gearset import MESH, PAPER_RESET_PLAY_DEG, SQUARE


def _start_angles_deg(task: str, protocol: str, n: int = 400) -> np.ndarray:
    env = make_env(task, T=1, protocol=protocol)
    var = env.default_variation()
    keys = jax.random.split(jax.random.key(0), n)
    return np.degrees(np.asarray(jax.vmap(lambda k: env.work_angles(k, var))(keys)))


@pytest.mark.parametrize("task, aligned", [("square", -SQUARE["shaft_yaw_deg"]),
                                           ("mesh", -MESH["mate_phase"] * 360.0 / MESH["teeth"])])
def test_paper_protocol_starts_the_work_piece_near_where_it_was_assembled(task, aligned):
    a = _start_angles_deg(task, "paper")
    assert abs(a - aligned).max() <= PAPER_RESET_PLAY_DEG + 1e-4
    assert a.std() > PAPER_RESET_PLAY_DEG / 3  # spread over the range, not a constant
    u = _start_angles_deg(task, "unknown-angle")
    half = SQUARE["angle_range_deg"] if task == "square" else MESH["angle_range_deg"]
    assert abs(u).max() <= half + 1e-4 and abs(u).max() > 0.9 * half


def test_mesh_paper_angle_puts_the_mating_gear_in_mesh():
    """The held gear meets the mounted one in mesh when ``alpha + beta = -mate_phase`` pitches
    (``gearset.prune_tooth_pairs``' geometry): at the held gear's nominal yaw, the paper
    protocol's centre is that ``beta``, one tooth gap off the scene's out-of-mesh phase."""
    pitch = 360.0 / MESH["teeth"]
    centre = make_env("mesh", T=1, protocol="paper").task.spec.paper_work_angle_deg[0]
    assert math.isclose((centre / pitch + MESH["mate_phase"]) % 1.0, 0.0, abs_tol=1e-9)


def test_protocols_agree_and_are_validated():
    assert C.PROTOCOLS == PROTOCOLS == ("unknown-angle", "paper")
    assert C.EnvConfig.protocol == MJXEnv.protocol == "paper"  # vicjax-train's default is the library's
    peg = make_env("peg", T=1, protocol="paper")
    assert float(peg.default_variation().work_angle_deg) == 0.0 and peg.protocol == "paper"
    with pytest.raises(ValueError, match="protocol must be one of 'unknown-angle', 'paper'"):
        make_env("peg", T=1, protocol="paper-ish")
    assert C.job_config(task="square", protocol="paper").env.protocol == "paper"
    with pytest.raises(ValueError, match="--protocol must be one of unknown-angle, paper"):
        C.job_config(protocol="random")
    assert C.job_config(task="square").env.protocol == "paper"  # vicjax-train's default
    assert C.job_config(task="linear").env.protocol == "paper"  # the default, which the linear system ignores
    with pytest.raises(ValueError, match="the linear test system has none"):
        C.job_config(task="linear", protocol="unknown-angle")


def test_aim_error_is_the_trials_goal_error_seen_at_the_target_pose():
    """``MJXEnv.aim_error``: without errors the target pose puts the tip on the goal axis at the goal
    depth; with only the goal error the tip's offset from the axis is minus that error (drawn here
    from the trial key as ``MJXEnv._trial_model`` does); a grasp rotation about the goal axis shows as
    the yaw; the work angles are the trial's (``work_angles`` of the same key)."""
    env = make_env("mesh", T=1, protocol="paper")
    cond = env.default_condition()
    keys = jax.random.split(jax.random.key(3), 6)
    aim = jax.jit(jax.vmap(env.aim_error, in_axes=(0, None, None)))  # one compile: the variation is traced
    zero = env.nominal_variation()
    tip, yaw, work = aim(keys, cond, zero)
    np.testing.assert_allclose(np.asarray(tip), np.tile([0.0, 0.0, -env.task.spec.goal_depth], (6, 1)), atol=2e-5)
    np.testing.assert_allclose(np.asarray(yaw), 0.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(work), 0.0, atol=1e-6)

    std = 0.001
    tip_g, _, _ = aim(keys, cond, zero._replace(goal_offset_std=jnp.float32(std)))
    draws = np.stack([std * np.asarray(jax.random.normal(jax.random.split(jax.random.split(k, 3)[0], 4)[0], (2,)))
                      for k in keys])  # the goal's x, y error (the goal frame is level and unrotated in x, y)
    np.testing.assert_allclose(np.asarray(tip_g)[:, :2] - np.asarray(tip)[:, :2], -draws, atol=2e-6)

    var = env.default_variation()
    _, yaw_d, work_d = aim(keys, cond, var)
    want = np.degrees(np.stack([np.asarray(env.work_angles(jax.random.split(k, 3)[0], var)) for k in keys]))
    np.testing.assert_allclose(np.asarray(work_d), want, atol=1e-4)
    assert 0.0 < np.abs(np.asarray(yaw_d)).max() < 5 * float(var.grasp_rot_std_deg)
