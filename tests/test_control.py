"""Controllers vs a float64 NumPy transcription of the paper's Eq. (weak_hybrid).

The MJX data come from a native MuJoCo state (``mjx.put_data`` after ``mj_forward``), the
reference Jacobian from MuJoCo's own ``mj_jacSite``; controllers run eagerly (no MJX
compile), so this file is cheap.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jax.numpy as jnp

from vicjax import control as ctl
from vicjax.sim import load_task


@pytest.fixture(scope="module")
def setup():
    task = load_task("peg")
    m = task.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    q = np.asarray(task.spec.rest_posture) + 0.1 * rng.standard_normal(7)
    qd = 0.3 * rng.standard_normal(7)
    d.qpos[list(task.qpos_adr)] = q
    d.qvel[list(task.dof_adr)] = qd
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
    J = np.concatenate([jp, jr])[:, list(task.dof_adr)]
    data = mjx.put_data(m, d)
    return task, ctl.ArmIndex.from_task(task), data, q, qd, J, d


def test_tip_jacobian_matches_mujoco(setup):
    task, arm, data, q, qd, J, d = setup
    np.testing.assert_allclose(np.asarray(ctl.tip_jacobian(data, arm)), J, atol=2e-5)
    # any point on the tool: compare with mj_jac at an offset point of the held body
    pt = d.site_xpos[task.tcp_site] + np.array([0.03, -0.02, 0.05])
    jp, jr = np.zeros((3, task.mj_model.nv)), np.zeros((3, task.mj_model.nv))
    mujoco.mj_jac(task.mj_model, d, jp, jr, pt, task.held_body)
    jacp, jacr = ctl.point_jacobian(data, jnp.asarray(pt, jnp.float32), arm)
    np.testing.assert_allclose(np.asarray(jacp), jp[:, list(task.dof_adr)], atol=2e-5)
    np.testing.assert_allclose(np.asarray(jacr), jr[:, list(task.dof_adr)], atol=2e-5)


def test_weak_hybrid_matches_reference(setup):
    task, arm, data, q, qd, J, _ = setup
    gains = ctl.WeakHybridGains(s1=(1.0, 0.5, 1.0, 0.8, 1.0, 1.0, 0.3), s2=(1.0, 1.0, 0.7, 1.0, 0.9, 1.0, 1.0))
    q_star = q + 0.02
    F = np.array([1.5, -2.0, -4.0, 0.1, -0.05, 0.02])
    got = np.asarray(ctl.weak_hybrid_torque(data, jnp.asarray(F, jnp.float32), jnp.asarray(q_star, jnp.float32), arm,
                                            gains))
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    ref = np.asarray(gains.s1) * (-kp * (q - q_star) - kd * qd) + np.asarray(gains.s2) * (J.T @ F)
    lim = np.asarray(task.torque_limit)
    ref = np.clip(ref, -lim, lim)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


def test_task_space_stiffness_matches_reference(setup):
    """task_kp: K_qp = J^T diag(task_kp) J (with the null-space term kn for the redundancy: K_qp + kn (I - J^+ J)),
    float64 NumPy transcription; the loop's static tip stiffness J^+T K_qp J^+ is diag(task_kp) (no axis
    coupling), unlike diagonal joint gains."""
    task, arm, data, q, qd, J, _ = setup
    kc = (450.0, 280.0, 320.0, 110.0, 70.0, 11.0)
    gains = ctl.WeakHybridGains(task_kp=kc, kn=(30.0,) * 7, s1=(1.0, 0.5, 1.0, 0.8, 1.0, 1.0, 0.3))
    q_star = q + np.linspace(-0.02, 0.03, 7)
    F = np.array([1.5, -2.0, -4.0, 0.1, -0.05, 0.02])
    got = np.asarray(ctl.weak_hybrid_torque(data, jnp.asarray(F, jnp.float32), jnp.asarray(q_star, jnp.float32), arm,
                                            gains))
    Jp = J.T @ np.linalg.inv(J @ J.T + gains.damping * np.eye(6))  # J^+ (damped)
    N = 30.0 * (np.eye(7) - Jp @ J)
    K = J.T @ np.diag(kc) @ J + N
    ref = np.asarray(gains.s1) * (-J.T @ np.diag(kc) @ J @ (q - q_star) - np.asarray(gains.kd) * qd) + J.T @ F
    ref = ref - N @ (q - q_star)
    lim = np.asarray(task.torque_limit)
    np.testing.assert_allclose(got, np.clip(ref, -lim, lim), rtol=1e-4, atol=2e-3)
    # the tip stiffness of the loop: diagonal task_kp here; strongly coupled with the diagonal joint gains
    Jpinv = np.linalg.pinv(J)
    tip = Jpinv.T @ K @ Jpinv
    np.testing.assert_allclose(tip, np.diag(kc), atol=5e-3 * max(kc))  # 0.5%: the damped pseudo-inverse (1e-4)
    C = J @ np.diag(1 / np.asarray(ctl.WeakHybridGains().kp)) @ J.T  # compliance of diagonal joint gains
    assert np.abs(C[0, 2]) > 0.1 * np.sqrt(C[0, 0] * C[2, 2])


def test_null_space_term_is_invisible_at_the_tip(setup):
    """(I - J^T J^T+) tau_null produces no tip wrench: J^T+ of the difference is ~0."""
    task, arm, data, q, qd, J, _ = setup
    q_star = q + np.linspace(-0.05, 0.05, 7)
    g0 = ctl.WeakHybridGains(kp=(0.0,) * 7, kd=(0.0,) * 7)
    g1 = ctl.WeakHybridGains(kp=(0.0,) * 7, kd=(0.0,) * 7, kn=(5.0,) * 7, damping=1e-9)
    F = jnp.zeros(6)
    qs = jnp.asarray(q_star, jnp.float32)
    dtau = np.asarray(ctl.weak_hybrid_torque(data, F, qs, arm, g1)) - np.asarray(ctl.weak_hybrid_torque(data, F, qs, arm, g0))
    assert np.abs(dtau).max() > 1e-3  # the term is there...
    wrench = np.linalg.lstsq(J.T, dtau, rcond=None)[0]
    np.testing.assert_allclose(J.T @ wrench, 0.0, atol=2e-3 * np.abs(dtau).max() + 1e-4)  # ...and in the null space


def test_torque_limits_clip(setup):
    task, arm, data, *_ = setup
    big = jnp.full((7,), 1e4)
    np.testing.assert_allclose(np.asarray(ctl.torque_control(data, big, arm)), task.torque_limit)
    out = ctl.weak_hybrid_torque(data, jnp.array([0, 0, -1e5, 0, 0, 0.0]), jnp.zeros(7), arm)
    assert np.all(np.abs(np.asarray(out)) <= np.asarray(task.torque_limit) + 1e-6)


def test_limit_action_clips_each_component():
    lim = (20.0, 20.0, 20.0, 2.0, 2.0, 2.0)
    u = jnp.array([[35.0, -50.0, 5.0, 2.5, -0.5, -3.0], [0.0, 19.9, -20.0, 2.0, -2.0, 1.0]])
    np.testing.assert_allclose(np.asarray(ctl.limit_action(u, lim)),
                               [[20.0, -20.0, 5.0, 2.0, -0.5, -2.0], [0.0, 19.9, -20.0, 2.0, -2.0, 1.0]], rtol=1e-7)
    assert ctl.limit_action(u, None) is u


def test_joint_pd_reference(setup):
    task, arm, data, q, qd, _, _ = setup
    gains = ctl.JointPDGains()
    q_ref = q - 0.001
    got = np.asarray(ctl.joint_pd(data, jnp.asarray(q_ref, jnp.float32), arm, gains))
    ref = np.clip(-np.asarray(gains.kp) * (q - q_ref) - np.asarray(gains.kd) * qd, -np.asarray(task.torque_limit),
                  np.asarray(task.torque_limit))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


def test_gravity_torque_is_mujoco_gravcomp(setup):
    task, arm, data, *_ , d = setup
    np.testing.assert_allclose(np.asarray(ctl.gravity_torque(data, arm)), d.qfrc_gravcomp[list(task.dof_adr)],
                               rtol=1e-4, atol=1e-4)


def test_inertia_scaled_gains():
    kp, kd = ctl.inertia_scaled_gains([2.0, 1.0], omega=5.0, zeta=0.5)
    assert kp == (50.0, 25.0) and kd == (10.0, 5.0)


def test_default_gains_task_space_loop():
    mass = [2.0, 1.5, 1.0, 1.0, 0.5, 0.5, 0.5]
    plain = ctl.default_gains("opspace", mass)
    assert plain.task_kp == () and all(k == 0.0 for k in plain.kn)
    kc = (3000.0, 3000.0, 316.0, 400.0, 400.0, 10.8)
    g = ctl.default_gains("opspace", mass, task_kp=kc, kn=30.0)
    assert g.task_kp == kc and g.kn == (30.0,) * 7 and g.kd == plain.kd  # damping unchanged
    with pytest.raises(ValueError, match="task_kp"):
        ctl.default_gains("opspace", mass, task_kp=(1.0, 2.0))
    with pytest.raises(ValueError, match="task_kp"):
        ctl.default_gains("opspace", mass, task_kp=(1.0, -2.0, 1, 1, 1, 1))
    with pytest.raises(ValueError, match="kn"):
        ctl.default_gains("opspace", mass, task_kp=kc, kn=-1.0)


def test_every_task_uses_the_task_space_loop():
    from vicjax.sim import make_env
    from vicjax.sim.tasks import PEG_LOOP_TASK_KP

    for task in ("peg", "gear", "square", "mesh"):  # the gear set has the peg's loop
        g = make_env(task, T=1).gains
        assert g.task_kp == PEG_LOOP_TASK_KP and g.kn == (30.0,) * 7, task


def test_initial_exploration_noise_is_the_environments():
    from vicjax.mdgps import init_local_controller
    from vicjax.sim import make_env

    env = make_env("peg", T=3)
    assert env.action_std == (0.3, 0.3, 0.3, 0.03, 0.03, 0.03)
    assert make_env("peg", control="torque", T=1).action_std == (0.3,) * 7
    assert make_env("peg", control="joint_pd", T=1).action_std is None
    lg = init_local_controller(env, env.default_condition(), 3, 2.0)  # action_std None: the env's
    np.testing.assert_allclose(np.diagonal(np.asarray(lg.cov), axis1=1, axis2=2),
                               2.0 * np.square(env.action_std)[None].repeat(3, 0), rtol=1e-6)
    lg1 = init_local_controller(env, env.default_condition(), 3, 1.0, action_std=(1.0,) * 6)  # explicit: the reference's
    np.testing.assert_allclose(np.asarray(lg1.cov[0]), np.eye(6), atol=1e-7)


@pytest.mark.parametrize("control,bad", [("opspace", (7,)), ("torque", (6,)), ("joint_pd", (7, 1))])
def test_wrong_action_shape(setup, control, bad):
    task, arm, data, *_ = setup
    with pytest.raises(ValueError, match="action"):
        ctl.command(control, data, jnp.zeros(bad), jnp.zeros(7), arm)


def test_unknown_controller(setup):
    task, arm, data, *_ = setup
    with pytest.raises(ValueError, match="unknown controller"):
        ctl.command("impedance", data, jnp.zeros(6), jnp.zeros(7), arm)


def test_initial_controller_preload():
    """The first local controller's constant wrench (``TaskSpec.init_wrench``): the opspace action
    itself; the torque baseline's is the same wrench as joint torques, ``J(q*)^T w``, against
    MuJoCo's own ``mj_jacSite`` Jacobian at ``q*``; nothing for ``joint_pd`` or a task without one."""
    from vicjax.mdgps import init_local_controller
    from vicjax.sim import make_env
    from vicjax.sim.env import host_tcp_jacobian
    from vicjax.sim.tasks import PRELOAD_WRENCH, TaskSpec

    env = make_env("peg", T=3)
    w = np.asarray(env.task.spec.init_wrench)
    assert env.task.spec.init_wrench == PRELOAD_WRENCH and w[2] < 0  # presses down, into the bore
    cond = env.default_condition()
    lg = init_local_controller(env, cond, 3, 1.0)
    np.testing.assert_array_equal(np.asarray(lg.K), 0.0)
    np.testing.assert_allclose(np.asarray(lg.k), np.broadcast_to(w, (3, 6)), rtol=1e-6)

    tenv = make_env("peg", control="torque", T=3)
    tc = tenv.default_condition()
    _, u0 = tenv.init_controller(tc)
    ref = host_tcp_jacobian(tenv.task, np.asarray(tc.q_star, float)).T @ w
    np.testing.assert_allclose(np.asarray(u0), ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())
    assert np.abs(ref).max() > 0.1  # a real push, not a no-op

    for task in ("gear", "square", "mesh"):  # the gear set: the same preload
        assert make_env(task, T=1).task.spec.init_wrench == PRELOAD_WRENCH, task
    e = make_env("peg", control="joint_pd", T=1)  # kinematics only: no preload
    K0, u0 = e.init_controller(e.default_condition())
    assert np.all(np.asarray(K0) == 0) and np.all(np.asarray(u0) == 0)

    for bad in ((1.0, 2.0), (0, 0, float("nan"), 0, 0, 0)):
        with pytest.raises(ValueError, match="init_wrench"):
            TaskSpec(name="x", file="peg.xml", init_wrench=bad)
