"""Tasks 2-4 of the gear set (``gear``, ``square``, ``mesh``): models, feasibility, baselines.

CPU cost is dominated by ONE MJX compile per task: a batched rollout program of the
``opspace`` environment (T = 100, 5 s) vmapped over four cases (``square`` and ``mesh``:
six; one rollout each, own keys), shared by the tests through a module fixture:

0. the scripted press / search / insert strategy (:func:`vicjax.sim.scripted.task_strategy`)
   from the nominal start, no randomisation;
1. a straight insertion without search that misses the fit: ``gear`` 2.5 mm off the shaft
   (the compliant gear tilts into the 0.3-0.8 mm lead-in from up to ~1.5 mm off),
   ``square`` with the socket in its nominal orientation (the shaft stands 20 deg off),
   ``mesh`` with the teeth in their nominal orientation (0.4 pitch out of mesh);
2, 3 (square, mesh: 2-5). the scripted strategy under the task's default randomisation
   (goal error, grasp offset, joint offsets, F/T noise and, for ``square`` / ``mesh``, the
   work piece's start angle, unknown to the strategy: its yaw sweep searches it).

CI (``-m "not slow"``) runs the ``gear`` program only (~110 s of compile + run on a 2-core
CPU; ``square`` and ``mesh`` take ~130 s each): their models are checked and an MJX step traced in
CI, their feasibility rollouts run with ``pytest -m slow tests/test_gearset.py``.
The kinematics-only way-point baseline is checked on the host (IK reaches every way-point);
its MJX rollouts are behind ``slow``.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from vicjax.sim import TASKS, gearset, load_task, mjcf_path, scripted
from vicjax.sim.env import make_env

GEARSET = ("gear", "square", "mesh")
N_PER_CASE = 1


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


# ---------------------------------------------------------------------------- models ---
@pytest.mark.parametrize("name", GEARSET)
def test_shipped_model_matches_generator(name):
    assert mjcf_path(f"{name}.xml").read_text() == gearset.GEARSET_SCENES[name](), "run `python -m vicjax.sim.gearset`"


@pytest.mark.parametrize("name", GEARSET)
def test_loads_in_mujoco_and_mjx(name):
    assert name in TASKS
    task = load_task(name)  # parses with MuJoCo and puts the model on the device with MJX
    m = task.mj_model
    # the arm's joints come first (ids / qpos / dofs 0..6), as in peg
    assert task.qpos_adr == tuple(range(7)) and task.dof_adr == tuple(range(7))
    assert m.opt.timestep == pytest.approx(0.002)
    # every collision is an explicit pair of MJX-supported types; stiff contacts
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert np.all(m.pair_solref[:, 0] >= 2 * m.opt.timestep)
    box, cap = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE
    for a, b in zip(m.pair_geom1, m.pair_geom2):
        types = {int(m.geom_type[a]), int(m.geom_type[b])}
        assert types <= {int(box), int(cap)}, (m.geom(a).name, m.geom(b).name)
    # MJX has a function for every part of the model: a step traces (``gear``: the ``cases`` fixture's
    # rollouts run it in CI; ``square`` / ``mesh``: their ``slow`` rollouts; a compile here would cost ~20 s each)
    if name != "gear":
        from mujoco import mjx

        d = jax.eval_shape(mjx.step, task.model, mjx.make_data(task.model))
        assert d.qpos.shape == (m.nq,) and d.qpos.dtype == jnp.float32


def _apothem(m, prefix):
    """Inner face distance of a ring of boxes, from the compiled model (body frame)."""
    rs = []
    i = 0
    while mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{prefix}{i}") >= 0:
        g = m.geom(f"{prefix}{i}")
        rs.append(np.linalg.norm(g.pos[:2]) - g.size[0])
        i += 1
    assert rs and np.ptp(rs) < 1e-9
    return rs[0], i


def test_gear_fit_is_tightest():
    m = load_task("gear").mj_model
    apothem, n = _apothem(m, "gbore")
    r = m.geom("shaft_shank").size[0]
    clearance = 2 * (apothem - r)
    assert clearance == pytest.approx(0.08e-3, abs=1e-9) and clearance <= 0.1e-3
    # the peg's fit is looser (0.2 mm)
    pm = load_task("peg").mj_model
    assert clearance < 2 * (_apothem(pm, "bore")[0] - pm.geom("peg_shank").size[0])
    # the octagonal top lies inside the shaft radius (a lead-in, never a bulge)
    for i in range(4):
        g = m.geom(f"shaft_tip{i}")
        corner = math.hypot(g.size[0], g.size[1])
        assert r - 0.8e-3 < corner < r and r - 0.8e-3 < g.size[0] < r


def test_square_shaft_turns_on_a_friction_hinge():
    m = load_task("square").mj_model
    j = m.joint("shaft_hinge")
    assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE and np.allclose(j.axis, [0, 0, 1])
    assert m.dof_frictionloss[j.dofadr[0]] > 0 and m.dof_damping[j.dofadr[0]] > 0
    a, n = _apothem(m, "sqbore")
    assert n == 4
    assert 2 * (a - m.geom("sq_shaft_box").size[0]) == pytest.approx(gearset.SQUARE["clearance"], abs=1e-9)
    # the shaft's faces stand shaft_yaw_deg off the socket's nominal orientation
    body = m.body("sq_shaft")
    yaw = 2 * math.atan2(body.quat[3], body.quat[0])
    assert math.degrees(yaw) == pytest.approx(gearset.SQUARE["shaft_yaw_deg"])


def test_mesh_teeth_and_pruned_pairs():
    m = load_task("mesh").mj_model
    n = gearset.MESH["teeth"]
    names = [m.geom(i).name for i in range(m.ngeom)]
    assert sum(x.startswith("tooth") for x in names) == n and sum(x.startswith("mtooth") for x in names) == n
    pairs = gearset.prune_tooth_pairs()
    tooth_pairs = [(m.geom(a).name, m.geom(b).name) for a, b in zip(m.pair_geom1, m.pair_geom2)
                   if m.geom(a).name.startswith("tooth")]
    assert len(tooth_pairs) == len(pairs) < n * n // 10
    # teeth on the far sides of the two gears never touch; the ones on the line of centres can
    assert (0, n - 1) in pairs or (0, 0) in pairs
    assert all(not (n // 4 < i < 3 * n // 4) for i, _ in pairs)
    # independent check: with the held gear turned by a random yaw within the search range,
    # every tooth pair that MuJoCo finds overlapping (native collision) is a contact pair
    d = mujoco.MjData(m)
    env = make_env(load_task("mesh"))
    cond = env.default_condition()
    d.qpos[:7] = np.asarray(cond.q_star, float)
    mujoco.mj_kinematics(m, d)
    kept = set(tooth_pairs)
    tooth = [i for i, x in enumerate(names) if x.startswith("tooth")]
    mtooth = [i for i, x in enumerate(names) if x.startswith("mtooth")]
    rng = np.random.default_rng(0)
    pitch = 2 * math.pi / n
    held = m.body("held").id
    q_held = m.body_quat[held].copy()
    for _ in range(20):
        yaw = rng.uniform(-1, 1) * gearset.MESH["search_range"] * pitch
        d.qpos[7] = rng.uniform(-1, 1) * gearset.MESH["search_range"] * pitch  # the mate's hinge
        # turn the held gear about its own axis (held z) in the model
        m.body_quat[held] = _quat_mul(q_held, [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        mujoco.mj_kinematics(m, d)
        for a in tooth:
            for b in mtooth:
                dist = mujoco.mj_geomDistance(m, d, a, b, 1e-3, None)
                if dist < 0:
                    assert (names[a], names[b]) in kept, (names[a], names[b], yaw)
    m.body_quat[held] = q_held


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


# ---------------------------------------------------------------- way-point baseline ---
@pytest.mark.parametrize("name", GEARSET)
def test_waypoints_reach_their_poses(name):
    env = make_env(name, control="joint_pd", T=100)
    cond = env.default_condition()
    q, t = scripted.waypoint_targets(env, cond)
    wps = scripted.WAYPOINTS[name]
    assert q.shape == (len(wps) + 1, 7) and np.all(np.diff(t) > 0) and t[-1] < env.T * env.dt_control
    assert len(wps) >= (3 if name in ("square", "mesh") else 2)  # way-points, not just the goal
    np.testing.assert_allclose(q[0], np.asarray(cond.q0), atol=1e-6)
    m = env.task.mj_model
    d = mujoco.MjData(m)
    for qk, (h, yaw, _) in zip(q[1:], wps):
        d.qpos[:7] = qk
        mujoco.mj_kinematics(m, d)
        pos, rot = scripted.tool_pose(env, cond, h, yaw)
        np.testing.assert_allclose(d.site_xpos[env.task.tcp_site], pos, atol=1e-6)
        np.testing.assert_allclose(d.site_xmat[env.task.tcp_site].reshape(3, 3), rot, atol=1e-5)
    # the final way-point is the seated pose: the goal of the cost (tcp at goal_depth)
    gp = scripted.tool_pose(env, cond, -env.task.spec.goal_depth)[0]
    assert wps[-1][0] == pytest.approx(-env.task.spec.goal_depth)
    np.testing.assert_allclose(np.asarray(cond.points_target[:3]), gp, atol=1e-6)
    pol, params = scripted.waypoint_baseline(env, cond)
    u = pol(params, jnp.zeros(32), jnp.zeros(6), jnp.int32(10), jnp.zeros(7))
    assert u.shape == (7,)


def test_bad_input():
    with pytest.raises(ValueError, match="opspace"):
        scripted.twist_search(make_env("gear", control="joint_pd", T=10))
    env = make_env("gear", T=10)
    with pytest.raises(ValueError, match="joint_pd"):
        scripted.waypoint_baseline(env)
    with pytest.raises(ValueError, match="positive"):
        scripted.twist_search(env, press=0.0)
    with pytest.raises(ValueError, match="yaw_rate"):
        scripted.twist_search(env, twist=True, yaw_amp=0.5, yaw_rate=0.0)
    with pytest.raises(ValueError, match="yaw_amp"):
        scripted.twist_search(env, twist=True, yaw_amp=-0.1, yaw_rate=0.5)
    with pytest.raises(ValueError, match="increase"):
        scripted.waypoint_targets(make_env("gear", control="joint_pd", T=10), waypoints=((0.0, 0.0, 1.0), (0.0, 0.0, 0.5)))


def test_jam_relief_lifts_on_a_blocked_twist():
    """The twist strategy's jam relief: above the release depth, a filtered moment about the
    tool axis beyond ``jam_moment`` replaces the capped push (``-press`` along the goal axis)
    by the lift ``jam_lift`` and lets the yaw go (as once released: the action is that of the
    released strategy plus the change of push); below the threshold, past the release depth,
    with the relief off or without the twist search, the F/T reading does not enter."""
    from vicjax.sim.env import POINT_OFFSET

    env = scripted.strategy_env(make_env("mesh", T=10))
    pol, on = scripted.task_strategy(env, jam_moment=1.0, jam_lift=2.5)
    _, off = scripted.task_strategy(env, jam_moment=0.0)
    _, no_twist = scripted.task_strategy(env, search=False, jam_moment=1.0, jam_lift=2.5)  # part of the search
    axis, goal, R = np.asarray(on.axis), np.asarray(on.goal), np.asarray(on.R_goal)

    def state(height):
        p0 = goal + height * axis
        x = np.zeros(32, np.float32)
        x[14:17], x[17:20], x[20:23] = p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]
        return jnp.asarray(x)

    t, eps = jnp.int32(60), jnp.zeros(6)  # 3 s: the search is on, the reference far below
    quiet, blocked = jnp.zeros(6), jnp.zeros(6).at[5].set(-1.5)
    let_go = on._replace(release_depth=jnp.float32(-1.0), jam_moment=jnp.float32(0.0))  # yaw released
    lift = (2.5 + float(on.press)) * np.concatenate([axis, np.zeros(3)])  # -press -> +2.5 N
    for h in (0.003, -0.5 * float(on.release_depth)):  # above the entrance; dropped in, not released
        x = state(h)
        u0, u1 = (np.asarray(pol(on, x, f, t, eps)) for f in (quiet, blocked))
        np.testing.assert_allclose(u1, np.asarray(pol(let_go, x, quiet, t, eps)) + lift, atol=1e-4)
        assert np.abs(u1 - u0).max() > 1.0
        np.testing.assert_array_equal(np.asarray(pol(on, x, blocked.at[5].set(0.9), t, eps)), u0)  # below threshold
        for other in (off, no_twist):
            np.testing.assert_array_equal(np.asarray(pol(other, x, blocked, t, eps)), np.asarray(pol(other, x, quiet, t, eps)))
    deep = state(-1.5 * float(on.release_depth))  # released to the fit: the relief is off
    np.testing.assert_array_equal(np.asarray(pol(on, deep, blocked, t, eps)), np.asarray(pol(on, deep, quiet, t, eps)))
    with pytest.raises(ValueError, match="jam_moment and jam_lift"):
        scripted.twist_search(env, jam_moment=-1.0)
    with pytest.raises(ValueError, match="jam_moment and jam_lift"):
        scripted.twist_search(env, jam_moment=1.0, jam_lift=-2.0)


# -------------------------------------------------------------------- feasibility ---
_MISS = {"gear": dict(search=False, offset=(0.0, 0.0025)), "square": dict(search=False), "mesh": dict(search=False)}
# randomised rollouts of the strategy per task (cases 2..); square / mesh: four, so that
# their yaw search meets several unknown start angles (the fixture's keys draw the square
# shaft 13-42 deg and the mating gear 2.6-8.5 deg off nominal)
N_RANDOMISED = {"square": 4, "mesh": 4}


# ``square`` / ``mesh`` behind ``slow``: see the module docstring
@pytest.fixture(scope="module", params=["gear"] + [pytest.param(n, marks=pytest.mark.slow) for n in ("square", "mesh")])
def cases(request):
    name = request.param
    env = scripted.strategy_env(make_env(name, control="opspace", state="plain", T=100, protocol="unknown-angle"))
    cond = env.default_condition()
    pol, strat = scripted.task_strategy(env, cond)
    _, miss = scripted.task_strategy(env, cond, **_MISS[name])
    nominal, default = env.nominal_variation(), env.default_variation()
    n_rand = N_RANDOMISED.get(name, 2)
    params = _stack([strat, miss] + [strat] * n_rand)
    var = _stack([nominal, nominal] + [default] * n_rand)
    keys = jax.random.split(jax.random.key(7), 2 + n_rand)

    @jax.jit
    def run(params, var, keys):
        return jax.vmap(lambda p, v, k: env.rollout_info(pol, p, k, N_PER_CASE, cond, 1.0, v))(params, var, keys)

    s, info = jax.block_until_ready(run(params, var, keys))
    return env, s, info


def test_no_nan_no_penetration(cases):
    env, s, info = cases
    for leaf in jax.tree.leaves((s, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    md = np.asarray(info.min_dist)
    # transient impacts (the part dropping onto the seat, the spiral's rim contacts) reach a
    # few tenths of a mm, against 4 mm walls: nothing passes through a part
    assert md.min() > -1.0e-3
    assert np.median(md[0, :, -10:]) > -0.02e-3  # seated and pressed: resting penetration < 20 um
    depth = -np.asarray(info.tip_local)[..., 2]
    assert depth.max() < env.task.spec.goal_depth + 2e-4  # never through the plate


def test_scripted_strategy_succeeds_from_nominal(cases):
    env, s, info = cases
    assert np.all(np.asarray(s.success[0]))
    assert np.asarray(-info.tip_local[0, :, -1, 2]).min() > env.task.spec.goal_depth - 1e-3  # seated


def test_insertion_without_search_fails(cases):
    env, s, info = cases
    assert not np.any(np.asarray(s.success[1]))
    # it stays on top of the fit: never more than the lead-in / a tooth-top contact deep
    name = env.task.spec.name
    stuck = {"gear": 1e-3, "square": 1e-3, "mesh": gearset.MESH["shaft_height"] - gearset.MESH["thickness"] + 1e-3}
    assert np.asarray(-info.tip_local[1, :, :, 2]).max() < stuck[name]


def test_search_finds_unknown_work_angle(cases):
    """Under the default randomisation (the work piece's start angle unknown to the policy,
    and goal / grasp / joint / F/T errors) the yaw sweep still seats the part: mesh in
    at least 3 of the 4 randomised cases (15/16, 14/16 and 16/16 in three 16-trial CPU runs of
    ``python benchmarks/bench_mjx_success.py --tasks mesh --kinds force --trials 16 --seed S``),
    square in at least half (14/16 and 9/16: the
    shaft dragged round by a socket caught past alignment, and goal errors beyond the
    0.5 mm chamfers, still defeat it). The cases' start angles are far from nominal, so the
    fixed-angle strategy's answer would not do."""
    env, s, info = cases
    name = env.task.spec.name
    if name not in ("square", "mesh"):
        pytest.skip("square / mesh only")
    ok = np.asarray(s.success[2:]).ravel()
    r = env.task.spec.work_angle_range_deg
    var = env.default_variation()
    keys = jax.random.split(jax.random.key(7), 2 + N_RANDOMISED[name])[2:]
    start = np.degrees([float(env.work_angles(jax.random.split(jax.random.split(k, 1)[0], 3)[0], var)[0])
                        for k in keys])
    assert np.abs(start).max() > 0.6 * r  # the sweep meets angles the nominal answer misses
    need = len(ok) - 1 if name == "mesh" else len(ok) // 2
    assert ok.sum() >= need, (ok, np.round(start, 1))
    # the seated ones are seated to the task's depth
    depth = -np.asarray(info.tip_local[2:, :, -1, 2]).ravel()
    assert np.all(depth[ok] >= env.task.spec.success_depth)


def test_square_shaft_turns_at_contact(cases):
    env, s, info = cases
    if env.task.spec.name != "square":
        pytest.skip("square only")
    # the free-turning shaft is dragged along by the gear's contact (nominal cases: the
    # shaft starts at its nominal angle, hinge 0; the randomised ones start elsewhere)
    hinge = np.asarray(info.final_qpos[:2, ..., 7])
    assert np.abs(hinge).max() > 1e-3


def test_work_angles_randomised():
    """The square shaft's and the mating gear's start angles are drawn per trial,
    U(-r, r) deg off nominal (r = the task's work_angle_range_deg: the shaft's faces /
    the tooth phase are unknown), from the trial key, and nominal_variation turns it off;
    the drawn angle is the hinge's start angle in the simulation (square: the shaft's
    faces then stand shaft_yaw_deg + angle off the socket's nominal orientation)."""
    keys = jax.random.split(jax.random.key(3), 256)
    for name, period in (("square", 90.0), ("mesh", 360.0 / gearset.MESH["teeth"])):
        env = make_env(name, T=1, protocol="unknown-angle")
        r = env.task.spec.work_angle_range_deg
        assert r == pytest.approx(period / 2)  # any orientation modulo the part's symmetry
        assert len(env.task.work_qpos_adr) == 1 and env.task.work_qpos_adr[0] >= 7
        var = env.default_variation()
        a = np.degrees(np.asarray(jax.vmap(lambda k: env.work_angles(k, var))(keys)))[:, 0]
        assert np.abs(a).max() <= r + 1e-4 and a.min() < -0.8 * r and a.max() > 0.8 * r
        assert abs(a.mean()) < 0.15 * r and np.std(a) == pytest.approx(r / math.sqrt(3), rel=0.15)
        np.testing.assert_array_equal(np.asarray(env.work_angles(keys[0], var)), np.asarray(env.work_angles(keys[0], var)))
        np.testing.assert_array_equal(np.asarray(env.work_angles(keys[0], env.nominal_variation())), 0.0)
    for name in ("peg", "gear"):
        env = make_env(name, T=1)
        assert env.task.work_qpos_adr == () and env.work_angles(keys[0], env.default_variation()).shape == (0,)
    # the angle reaches the simulation: MJX start data vs the native MuJoCo shaft pose
    env = make_env("square", T=1)
    cond = env.default_condition()
    ang = jnp.asarray([0.3], jnp.float32)
    d = jax.jit(lambda q, w: env._initial_data(env.task.model, q, w))(cond.q0, ang)
    m = env.task.mj_model
    dn = mujoco.MjData(m)
    dn.qpos[:7] = np.asarray(cond.q0, float)
    dn.qpos[7] = 0.3
    mujoco.mj_kinematics(m, dn)
    body = m.body("sq_shaft").id
    np.testing.assert_allclose(np.asarray(d.xmat[body]).reshape(3, 3), dn.xmat[body].reshape(3, 3), atol=1e-6)
    yaw = math.degrees(math.atan2(dn.xmat[body][3], dn.xmat[body][0]))
    assert yaw == pytest.approx(gearset.SQUARE["shaft_yaw_deg"] + math.degrees(0.3), abs=1e-3)


# ------------------------------------------------------------------------ slow ---
@pytest.mark.slow
@pytest.mark.parametrize("name", GEARSET)
def test_kinematics_only_baseline(name):
    """The way-point baseline (IK way-points, stiff joint PD) seats the part when the model is exact."""
    env = make_env(name, control="joint_pd", T=100)
    cond = env.default_condition()
    pol, params = scripted.waypoint_baseline(env, cond)
    off = env.nominal_variation()
    s_nom, _ = env.rollout_info(pol, params, jax.random.key(0), 1, cond, 1.0, off)
    assert bool(np.asarray(s_nom.success).all())
