"""The two reset protocols (``MJXEnv(protocol=...)``, ``--protocol``): the work piece's start angles
each draws, and their validation."""

from __future__ import annotations

import math

import jax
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
