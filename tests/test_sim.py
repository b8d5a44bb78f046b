"""The simulated world: models, MJX rollouts, F/T sensing, feasibility of the peg task.

CPU cost is dominated by three MJX compiles, each shared by several tests through module
fixtures: a 60-step ``mjx.step`` scan (model tests), a T = 4 program of the residual
environment (``search="twist"``, ``action_limit``; run twice: determinism) and ONE batched
rollout program of the ``opspace`` environment (T = 100, 5 s), vmapped over eleven cases x
two samples:

0. the scripted press/spiral/insert strategy from the nominal start, no randomisation;
1. a straight-down insertion onto the nominal hole while the true hole is 1 mm off (the
   controller is not told), no randomisation;
2. pressing with a commanded 10 N on the base plate's flat face (boss moved 3 cm away),
   default randomisation (F/T noise included);
3. the scripted strategy under the default randomisation;
4-6. the straight insertion 1 mm off in the three other horizontal directions;
7-10. peg's press-and-search strategy (``scripted.STRATEGY["peg"]``): 1 mm off, the same without
   its search, and twice under the default randomisation (selected per case in the same program);
   case 7's first steps are also the reference of the residual environment's zero residual.
"""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jax
import jax.numpy as jnp

from _hlo import dot_precisions
from vicjax.sim import TASKS, build, load_task, mjcf_path, scripted
from vicjax.sim.env import Condition, host_tcp_jacobian, make_env
from vicjax.types import Samples

N_PER_CASE = 2


# ---------------------------------------------------------------------------- models ---
def test_import_prints_nothing():
    """``import vicjax.sim`` writes nothing to stdout: MJX >= 4.1's note that the optional
    Warp backend is missing ("Failed to import warp: ...") is dropped by ``vicjax._mjx``."""
    p = subprocess.run([sys.executable, "-c", "import vicjax.sim, vicjax.control"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Failed to import" not in p.stdout, p.stdout
    assert p.stdout == "", p.stdout


@pytest.fixture(scope="module")
def task():
    return load_task("peg")


def test_shipped_model_matches_generator():
    assert mjcf_path("peg.xml").read_text() == build.peg_xml(), "run `python -m vicjax.sim.build`"


def test_model_dimensions(task):
    m = task.mj_model
    assert m.nq == 7 and m.nv == 7 and m.nu == 7
    # arm masses: the Sawyer's ~20.7 kg (links + base + head) minus the head, plus tool
    arm = sum(m.body_mass[m.body(f"l{i}").id] for i in range(7))
    assert 16.5 < arm < 17.5
    assert m.opt.timestep == pytest.approx(0.002)
    # every collision is an explicit pair; stiff contacts with solref[0] >= 2 dt
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert m.npair > 0 and np.all(m.pair_solref[:, 0] >= 2 * m.opt.timestep)
    # clearance: bore apothem - peg radius = 0.1 mm radial
    bore0 = m.geom("bore0")
    apothem = np.linalg.norm(bore0.pos[:2]) - bore0.size[0]
    assert apothem - m.geom("peg_shank").size[0] == pytest.approx(build.PEG["clearance"] / 2, abs=1e-9)


@pytest.fixture(scope="module")
def mjx_rest(task):
    """60 MJX steps (0.12 s) from the rest posture with zero command; and native MuJoCo."""
    m = task.mj_model
    q0 = np.asarray(task.spec.rest_posture)
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    native = []
    for _ in range(60):
        mujoco.mj_step(m, d)
        native.append(d.qpos.copy())
    dx = mjx.make_data(task.model).replace(qpos=jnp.asarray(q0, jnp.float32))
    step = jax.jit(lambda d: jax.lax.scan(lambda d, _: (mjx.step(task.model, d), d.qpos), d, None, length=60)[1])
    return np.asarray(step(dx)), np.array(native), q0


def test_mjx_steps_like_mujoco(mjx_rest):
    traj, native, q0 = mjx_rest
    assert np.all(np.isfinite(traj))
    np.testing.assert_allclose(traj[-1], native[-2], atol=1e-4)


def test_gravity_compensation_holds_still(task, mjx_rest):
    """Zero command: gravity compensation alone holds the arm; drift < 1e-4 rad over 5 s (native)."""
    traj, _, q0 = mjx_rest
    assert np.abs(traj - q0).max() < 1e-4  # MJX, first 0.12 s
    m = task.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    for _ in range(2500):
        mujoco.mj_step(m, d)
    assert np.abs(d.qpos - q0).max() < 1e-4
    assert np.abs(d.qvel).max() < 1e-4


# ------------------------------------------------------------------------- bad input ---
def test_unknown_task_lists_tasks():
    with pytest.raises(KeyError, match="known tasks: .*peg"):
        load_task("pegg")
    assert "peg" in TASKS


def test_unknown_parameter():
    with pytest.raises(TypeError, match="unknown parameter"):
        load_task("peg", hole_size=3)


def test_solver_iterations_override():
    """``TaskSpec.solver_iterations``: 0 keeps the file's Newton cap (6), N sets it on the host
    model and its MJX copy; anything else is refused with a message naming the field."""
    assert load_task("peg").mj_model.opt.iterations == 6
    t = load_task("peg", solver_iterations=12)
    assert t.mj_model.opt.iterations == 12 and int(t.model.opt.iterations) == 12 and t.spec.solver_iterations == 12
    for bad in (-1, 101, 2.5, True, "8"):
        with pytest.raises(ValueError, match="solver_iterations must be an integer from 1 to 100"):
            load_task("peg", solver_iterations=bad)


def test_missing_and_malformed_model(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_task("peg", path=tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='sphere'/></body></worldbody")
    with pytest.raises(ValueError, match="could not load model file"):
        load_task("peg", path=bad)
    other = tmp_path / "other.xml"
    other.write_text("<mujoco><worldbody><body><joint/><geom size='.1'/></body></worldbody></mujoco>")
    with pytest.raises(ValueError, match="no joint named 'j0'"):
        load_task("peg", path=other)


def test_bad_env_arguments(task):
    with pytest.raises(ValueError, match="unknown controller"):
        make_env(task, control="impedance")
    with pytest.raises(ValueError, match="state must be"):
        make_env(task, state="full")
    with pytest.raises(ValueError, match="multiple of the physics step"):
        make_env(task, dt_control=0.051)
    for bad in ((20.0,) * 5, (20.0,) * 5 + (0.0,), (20.0,) * 5 + (float("inf"),)):
        with pytest.raises(ValueError, match="action_limit must be 6 positive finite bounds"):
            make_env(task, action_limit=bad)
    assert make_env(task, action_limit=[20, 20, 20, 2, 2, 2]).action_limit == (20.0,) * 3 + (2.0,) * 3
    with pytest.raises(ValueError, match="unknown search 'spiral'"):
        make_env(task, search="spiral")
    with pytest.raises(ValueError, match="needs control='opspace'"):
        make_env(task, control="torque", search="twist")


def _eqns(jaxpr):
    """Every equation of ``jaxpr`` and of the jaxprs nested in its equations' parameters."""
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            for sub in v if isinstance(v, (tuple, list)) else [v]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _eqns(inner)


LIMIT = (20.0, 20.0, 20.0, 2.0, 2.0, 2.0)


# peg's press-and-search case 7 of the shared ``cases`` program below: the hole this far off, not told
OFF_DIAG = (0.0007, -0.0007, 0.0)


@pytest.fixture(scope="module")
def residual_run(task):
    """ONE rollout program for the action-limit, search and determinism tests (each MJX program
    costs ~55-70 s to compile on the 2-core CPU): ``search="twist"`` with ``action_limit=LIMIT``,
    T = 4, 2 mean-action samples per case, vmapped over four cases: a constant residual of 100 N
    (beyond the limit), its clipped value and zero (the scripted strategy alone), all three on
    case 7's condition of ``cases`` (the hole ``OFF_DIAG`` off, no randomisation), and zero under
    the default randomisation. The compiled program runs twice with the same inputs."""
    env = make_env(task, search="twist", T=4, action_limit=LIMIT)
    cond = env.default_condition()
    cond = cond._replace(plate_offset=cond.plate_offset + jnp.array(OFF_DIAG, jnp.float32))
    big = jnp.array([100.0, -100.0, 5.0, 10.0, -10.0, 0.5], jnp.float32)
    clipped = jnp.array([20.0, -20.0, 5.0, 2.0, -2.0, 0.5], jnp.float32)
    us = jnp.stack([big, clipped, jnp.zeros(6, jnp.float32), jnp.zeros(6, jnp.float32)])
    nominal = env.nominal_variation()
    var = _stack([nominal] * 3 + [env.default_variation()])
    run = jax.jit(jax.vmap(lambda u, v: env.rollout_info(lambda p, x, ft, t, eps: p + 0.1 * eps, u, jax.random.key(3), 2,
                                                         cond, 0.0, v)[0]))
    traced = run.trace(us, var)
    lowered = traced.lower()
    exe = lowered.compile()
    out1, out2 = (jax.block_until_ready(exe(us, var)) for _ in range(2))
    return SimpleNamespace(env=env, cond=cond, clipped=clipped, traced=traced, hlo=lowered.as_text(), s=out1, again=out2)


def test_rollout_scans_start_batched(residual_run):
    """The rollout's two scans (T control steps, n_substeps physics steps) start with every carry
    batched (``vicjax.sim.env._batched_like``), so ``vmap`` batches each MJX body once, not 3-4
    times (the fixpoint of ``lax.scan``'s batching rule)."""
    env, traced = residual_run.env, residual_run.traced
    scans = {e.params["length"]: e for e in _eqns(traced.jaxpr.jaxpr) if e.primitive.name == "scan"}
    for length in (env.T, env.n_substeps):
        e = scans[length]
        carry = e.invars[e.params["num_consts"]: e.params["num_consts"] + e.params["num_carry"]]
        assert carry and all(v.aval.shape[:2] == (4, 2) for v in carry), [v.aval.str_short() for v in carry]


def test_action_limit_clips_what_the_controller_sees_and_the_samples_record(task, residual_run):
    """``MJXEnv(action_limit=...)``: a wrench beyond the limit is applied, and recorded, as its
    clipped value: the rollout of a policy commanding 100 N equals (bitwise, one program) that of
    a policy commanding the clipped 20 N, and its samples hold the clipped action."""
    assert make_env(task, action_limit=LIMIT).action_limit == LIMIT
    clipped, s = residual_run.clipped, residual_run.s
    np.testing.assert_array_equal(np.asarray(s.u[0]), np.broadcast_to(np.asarray(clipped), s.u[0].shape))
    np.testing.assert_array_equal(np.asarray(s.x[0]), np.asarray(s.x[1]))
    assert np.all(np.isfinite(np.asarray(s.x)))


def test_search_runs_the_scripted_strategy_under_a_residual(task, residual_run, cases):
    """``MJXEnv(search="twist")``: a zero residual reproduces the scripted strategy's rollout
    (case 7 of ``cases``: the strategy as the policy of the plain environment, same condition,
    no randomisation; its first T = 4 steps, to float32 rounding: the action limit bounds the
    residual only), the samples record the residual, the initial controller's constant action
    is zero, and a condition made by another environment is refused."""

    env_s, cs, s = residual_run.env, residual_run.cond, residual_run.s
    env_p = make_env(task, T=4)
    cp = env_p.default_condition()
    assert isinstance(cs.search, scripted.TwistParams) and cp.search is None
    assert np.all(np.asarray(env_s.init_controller(cs)[1]) == 0)
    assert np.any(np.asarray(env_p.init_controller(cp)[1]) != 0)  # peg's contact preload, without the search
    pol, params = scripted.task_strategy(env_p, cp)
    # the strategy the search environment runs is the one case 7 ran as a policy (T = 100)
    _, case7 = scripted.task_strategy(make_env(task, T=100), cp)
    jax.tree.map(np.testing.assert_array_equal, cs.search, params)
    jax.tree.map(np.testing.assert_array_equal, params, case7)
    sc, _ = cases
    expected = np.asarray(sc.x[7, :, :env_s.T])
    # two programs, so float32 rounding may differ (seen: 1e-8); without the strategy the arm drifts by mm
    np.testing.assert_allclose(np.asarray(s.x[2]), expected, rtol=0, atol=1e-5)
    assert np.all(np.asarray(s.u[2]) == 0) and np.abs(np.asarray(sc.u[7, :, :env_s.T])).max() > 1.0
    key = jax.random.key(3)
    with pytest.raises(ValueError, match="has no search parameters"):
        env_s.rollout(pol, params, key, 2, cp, 1.0)
    with pytest.raises(ValueError, match="carries search parameters"):
        env_p.rollout(pol, params, key, 2, cs, 1.0)


def test_deterministic(residual_run):
    """The same compiled rollout program, run twice with the same keys, gives bit-identical samples
    (its fourth case draws the default randomisation: goal, grasp and joint errors, F/T noise)."""
    a, b = residual_run.s, residual_run.again
    assert not np.array_equal(np.asarray(a.x[3]), np.asarray(a.x[2]))  # the randomisation changed something
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# -------------------------------------------------------------------------- rollouts ---
@pytest.fixture(scope="module")
def env(task):
    return make_env(task, control="opspace", state="plain", T=100)


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


@pytest.fixture(scope="module")
def cases(env):
    cond = env.default_condition()
    pol, spiral = scripted.spiral_search(env, cond)
    # straight down onto the nominal hole while the true hole is 1 mm off (not told to the controller)
    _, straight = scripted.spiral_search(env, cond, spiral=False)
    off_1mm = cond._replace(plate_offset=cond.plate_offset + jnp.array([0.001, 0.0, 0.0], jnp.float32))
    press = spiral._replace(f_ff=jnp.zeros(6), press=jnp.float32(10.0), insert_force=jnp.float32(10.0),
                            k_lat=jnp.float32(0.0), spiral=jnp.float32(0.0), t_search=jnp.float32(0.0))
    flat = cond._replace(plate_offset=jnp.array([0.03, 0.0, 0.0], jnp.float32))  # boss 3 cm away
    # the straight insertion 1 mm off in the three other horizontal directions (cases 4-6)
    others = [cond._replace(plate_offset=cond.plate_offset + jnp.array(d, jnp.float32))
              for d in ([-0.001, 0.0, 0.0], [0.0, 0.001, 0.0], [0.0, -0.001, 0.0])]
    nominal, default = env.nominal_variation(), env.default_variation()
    # cases 7-10: peg's press-and-search strategy (scripted.STRATEGY["peg"]) in the same program,
    # selected per case (one compile instead of two; see test_peg_search_strategy_finds_an_offset_hole)
    twist_pol, twist = scripted.task_strategy(env, cond)
    _, twist_straight = scripted.task_strategy(env, cond, search=False)
    off_diag = cond._replace(plate_offset=cond.plate_offset + jnp.array(OFF_DIAG, jnp.float32))
    use_twist = jnp.array([0.0] * 7 + [1.0] * 4, jnp.float32)
    params = (use_twist, _stack([spiral, straight, press, spiral] + [straight] * 3 + [spiral] * 4),
              _stack([twist] * 7 + [twist, twist_straight, twist, twist]))
    conds = _stack([cond, off_1mm, flat, cond] + others + [off_diag, off_diag, cond, cond])
    var = _stack([nominal, nominal, default, default] + [nominal] * 3 + [nominal, nominal, default, default])
    keys = jnp.concatenate([jnp.stack([jax.random.key(42)] * 7), jax.random.split(jax.random.key(11), 4)])

    def both(P, x, ft, t, eps):
        return jnp.where(P[0] > 0, twist_pol(P[2], x, ft, t, eps), pol(P[1], x, ft, t, eps))

    @jax.jit
    def run(params, conds, var, keys):
        return jax.vmap(lambda p, c, v, k: env.rollout_info(both, p, k, N_PER_CASE, c, 1.0, v))(params, conds, var, keys)

    return jax.block_until_ready(run(params, conds, var, keys))


def test_shapes_and_contract(env, cases):
    s, info = cases
    assert isinstance(s, Samples)
    assert s.x.shape == (11, N_PER_CASE, env.T, 32) and s.u.shape == (11, N_PER_CASE, env.T, 6)
    assert s.ft.shape == (11, N_PER_CASE, env.T, 6) and s.success.shape == (11, N_PER_CASE)
    assert env.dX == 32 and env.dU == 6 and env.point_index == tuple(range(14, 23))
    assert env.target_x.shape == (32,)


def test_no_nan_no_penetration(env, cases):
    s, info = cases
    for leaf in jax.tree.leaves((s, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # resting penetration is a few um; impacts (entering the bore at a few cm/s) reach ~0.2 mm
    md = np.asarray(info.min_dist)
    assert md[[0, 2, 3]].min() > -0.3e-3
    # the straight insertions 1 mm off (cases 1, 4-6): a tip pressed onto the rim's edge, or sliding
    # off it into the bore, sinks in deeper (soft contact on an edge; 0.31-0.47 mm on an AVX-512 CPU)
    assert md[[1, 4, 5, 6]].min() > -0.6e-3
    assert np.median(md[0, :, -20:]) > -0.01e-3  # seated and pressed with 5 N: < 10 um
    # the bounds below are for the spiral strategy's cases 0-6; peg's press-and-search cases 7-10
    # have their own test (its randomised case 10 came 0.204 mm off-axis in the bore, within soft
    # contact of the 0.1 mm radial clearance, beyond this test's 0.2 mm bound)
    tip = np.asarray(info.tip_local)[:7]
    depth = -tip[..., 2]
    # never through the hole's bottom; inside the bore never further off-axis than the clearance
    assert depth.max() < env.task.spec.goal_depth + 2e-4
    lateral = np.linalg.norm(tip[..., :2], axis=-1)
    # in the bore (not on the plate beside it), below the tip's edge break: the shank's round
    # edge meets the rim up to ~3.4 mm deep while the tip face is already inside
    inside = (depth > 4e-3) & (lateral < build.PEG["radius"])
    assert lateral[inside].max() < build.PEG["clearance"] / 2 + 1e-4


def test_scripted_strategy_succeeds_from_nominal(cases):
    s, info = cases
    assert np.all(np.asarray(s.success[0]))
    assert np.asarray(-info.tip_local[0, :, -1, 2]).min() > 0.019  # seated: tip ~20 mm deep


def test_straight_insertion_1mm_off_mostly_jams(cases):
    """Straight down onto the nominal hole while it is 1 mm off (+x, -x, +y, -y): no better than a
    coin, and where it fails the tip stays on the rim. Which direction slides in depends on the
    CPU's float rounding (on an AVX-512 CPU +x does, and -x from 1 and 2 mm: the arm's compliance
    drags the tip that way; 1 of 4 in, failures up to 0.55 mm deep, a tip pressed onto the rim's
    edge sinking into it as soft contact on an edge does, bounded by 0.6 mm in
    ``test_no_nan_no_penetration``). "Jammed on the rim" is therefore < 1 mm of a 20 mm seat."""
    s, info = cases
    straight = [1, 4, 5, 6]
    ok = np.asarray(s.success)[straight].all(axis=1)  # the nominal variation: both rollouts alike
    assert ok.sum() <= 2, ok
    depth = (-np.asarray(info.tip_local)[straight, :, :, 2]).max(axis=(1, 2))
    assert np.all(depth[~ok] < 1e-3), depth  # jammed on the rim (its edge sinks in up to ~0.6 mm), not stuck halfway


def _friction_bound(env, q):
    """Largest tool force (per world axis) the joints' friction loss can hold: sum_i |[(J^T)^+]_ki| f_i."""
    J = host_tcp_jacobian(env.task, q)
    floss = env.task.mj_model.dof_frictionloss[list(env.task.dof_adr)]
    return np.abs(np.linalg.pinv(J.T))[:3] @ floss


def test_press_reads_commanded_force(env, cases):
    """Commanded F_tip = -10 N world z on a flat face: the F/T sensor (tool axis = -world z)
    reads Fz = +10 N, averaged over the last 2 s, within the joints' friction loss (static
    friction can hold that much of the command, ~1 N at the tool) plus 0.3 N (3 std of the
    filtered, averaged noise)."""
    s, info = cases
    ft = np.asarray(s.ft[2, :, -40:])  # [N, 40, 6]
    fz = ft[..., 2].mean(axis=1)
    bound = _friction_bound(env, np.asarray(env.default_condition().q_star))
    assert np.all(np.abs(fz - 10.0) < bound[2] + 0.3), (fz, bound)
    assert np.all(np.abs(fz - 10.0) < 1.5)
    # lateral forces small (noise std 2 N; peg's 3 kN/m lateral loop, linearised at q - q* =
    # 20 mm of blocked depth, adds up to ~2 N: 1.5-1.8 N measured)
    assert np.abs(ft[..., :2].mean(axis=1)).max() < 2.5


def test_scripted_under_randomisation(cases):
    s, info = cases
    # the strategy also copes with goal/grasp/joint randomisation and sensor noise
    assert np.asarray(s.success[3]).sum() >= 1


def test_peg_search_strategy_finds_an_offset_hole(env, cases):
    """``peg``'s scripted strategy (``scripted.STRATEGY["peg"]``, what ``search="twist"`` runs
    under the residual; cases 7-10 of the shared program): with the hole 1 mm off the nominal
    one (not told; the spoked tip's radial clearance is 0.35 mm) its spiral seats the peg, where
    the same strategy without the search rests on the face beside the hole; under the default
    randomisation it seats both trials (254 of 256:
    ``python benchmarks/bench_mjx_success.py --tasks peg --kinds force --trials 128 --seed S``, S = 0, 1)."""

    _, strat = scripted.task_strategy(env, env.default_condition())
    assert float(strat.spiral) == 1.0 and float(strat.k_lat) == 2000.0
    s, info = cases
    ok = np.asarray(s.success)[7:]
    depth = -np.asarray(info.tip_local[7:, :, -1, 2])
    assert ok[0].all() and np.all(depth[0] >= env.task.spec.success_depth), depth
    assert not ok[1].any() and np.all(depth[1] < 1e-3), depth  # on the face, < 1 mm deep
    assert ok[2:].all(), depth[2:]
    assert np.asarray(info.min_dist[7:]).min() > -1e-3  # no part passes through another
    assert (-np.asarray(info.tip_local[7:, ..., 2])).max() < env.task.spec.goal_depth + 2e-4  # nor the hole's bottom


def test_x0_mean_and_target(env):
    cond = env.default_condition()
    x0 = np.asarray(env.x0_mean(cond))
    assert x0.shape == (32,)
    np.testing.assert_allclose(x0[:7], np.asarray(cond.q0), atol=1e-6)
    np.testing.assert_allclose(x0[7:14], 0.0)
    # the start is start_height above the target along the goal axis (z up)
    pts0, pts_t = x0[14:23].reshape(3, 3), np.asarray(cond.points_target).reshape(3, 3)
    np.testing.assert_allclose(pts0 - pts_t, [[0, 0, env.task.spec.start_height + env.task.spec.goal_depth]] * 3,
                               atol=1e-5)


def test_point_jacobians_match_mujoco(env):
    """The three tool points' Jacobian [9, 7] vs MuJoCo's mj_jac (float64) at the start pose."""
    cond = env.default_condition()
    J = np.asarray(jax.jit(env.point_jacobians_at)(cond.q0))
    m = env.task.mj_model
    d = mujoco.MjData(m)
    d.qpos[list(env.task.qpos_adr)] = np.asarray(cond.q0, float)
    mujoco.mj_forward(m, d)
    p0, R = d.site_xpos[env.task.tcp_site], d.site_xmat[env.task.tcp_site].reshape(3, 3)
    ref = []
    for p in (p0, p0 + 0.05 * R[:, 0], p0 + 0.05 * R[:, 1]):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, p, env.task.held_body)
        ref.append(jp[:, list(env.task.dof_adr)])
    np.testing.assert_allclose(J, np.concatenate(ref), atol=2e-5)


def test_physics_traces_at_full_matmul_precision(task, residual_run):
    """Every matrix product of a rollout (MJX physics, the opspace torque law and the scripted
    strategy under the residual, the state's kinematics; ``residual_run``'s program), of
    ``x0_mean``, ``point_jacobians_at`` and the torque baseline's ``init_controller`` lowers
    with HIGHEST precision, so an NVIDIA GPU does not run them in TF32. Lowering only (no
    compile); JAX's default lowers them as DEFAULT."""
    env, cond = residual_run.env, residual_run.cond
    assert len(dot_precisions(residual_run.hlo)) > 50
    assert set(dot_precisions(residual_run.hlo)) == {("HIGHEST", "HIGHEST")}
    assert set(dot_precisions(env._x0_fn.lower(cond.q0).as_text())) == {("HIGHEST", "HIGHEST")}
    assert set(dot_precisions(jax.jit(env.point_jacobians_at).lower(cond.q0).as_text())) == {("HIGHEST", "HIGHEST")}
    torque = make_env(task, control="torque", T=2)
    lowered = jax.jit(torque.init_controller).lower(torque.default_condition()).as_text()
    assert set(dot_precisions(lowered)) == {("HIGHEST", "HIGHEST")}
    # the check itself tells the two apart
    with jax.default_matmul_precision("default"):
        plain = jax.jit(lambda a: a @ a).lower(jnp.ones((3, 3))).as_text()
    assert set(dot_precisions(plain)) == {("DEFAULT", "DEFAULT")}


@pytest.mark.parametrize("offset", [(0.01, 0, 0), (0, 0.02, 0), (-0.05, 0, 0), (0.035, -0.035, 0)])
def test_moved_plate_conditions(env, offset):
    """The generalisation test moves the base plate 1, 2, 5 cm: IK reaches start and target."""
    base, moved = env.default_condition(), env.make_condition(offset)
    shift = np.tile(np.asarray(offset, float), 3)
    np.testing.assert_allclose(np.asarray(moved.points_target) - np.asarray(base.points_target), shift, atol=1e-6)
    assert np.abs(np.asarray(moved.q_star) - np.asarray(base.q_star)).max() > 1e-3


def test_rollout_rejects_bad_condition(env):
    cond = env.default_condition()
    with pytest.raises(ValueError, match="cond.q0"):
        env.rollout(lambda p, x, f, t, e: jnp.zeros(6), None, jax.random.key(0), 1, cond._replace(q0=jnp.zeros(6)))
    with pytest.raises(ValueError, match="num_samples"):
        env.rollout(lambda p, x, f, t, e: jnp.zeros(6), None, jax.random.key(0), 0, cond)


def test_policy_with_wrong_action_shape(env):
    cond = env.default_condition()
    short = env.__class__(task=env.task, T=1)
    with pytest.raises(ValueError, match="action"):
        jax.eval_shape(lambda k: short.rollout(lambda p, x, f, t, e: jnp.zeros(7), None, k, 1, cond),
                       jax.random.key(0))


def test_augmented_and_torque_variants(task):
    aug = make_env(task, control="torque", state="augmented", T=1)
    assert aug.dX == 38 and aug.dU == 7
    cond = aug.default_condition()
    assert isinstance(cond, Condition)
    assert aug.target_x.shape == (38,)
    np.testing.assert_allclose(np.asarray(aug.target_x[32:]), 0.0)
    kin = make_env(task, control="joint_pd", T=1)
    assert kin.dX == 32 and kin.dU == 7 and kin.gains.kp[0] > 10 * make_env(task).gains.kp[0]


@pytest.mark.slow
def test_kinematics_only_baseline(task):
    """Kinematics only (joint way-points + stiff PD, no learning) tracks its way-points down
    to the goal's face but, with no compliance and no search, does not get the peg (0.2 mm
    clearance, 0.25 mm edge break) into a hole whose true position is off by a 1 mm
    calibration error (std per axis). With the default 0.3 mm it succeeds in ~3 of 4 trials:
    a blind insertion is caught by the edge break whenever the hole is within ~0.5 mm."""
    kin = make_env(task, control="joint_pd", T=100)
    pol, params = scripted.kinematic_baseline(kin)
    cond = kin.default_condition()
    var = kin.default_variation()._replace(goal_offset_std=jnp.float32(1e-3))
    s, info = jax.jit(lambda k: kin.rollout_info(pol, params, k, 4, cond, 0.0, var))(jax.random.key(1))
    assert np.all(np.isfinite(np.asarray(s.x)))
    depth = -np.asarray(info.tip_local)[:, -1, 2]
    assert np.all(depth > -0.5e-3)  # reached the face (or went in)
    assert np.asarray(s.success).mean() <= 0.5
