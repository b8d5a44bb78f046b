"""vicjax._newton: MJX's constraint solve with a fixed trip count agrees with MJX's own."""
import mujoco
import numpy as np
import pytest

import vicjax  # noqa: F401  (XLA flags first)
import jax
import jax.numpy as jnp

from vicjax import _newton
from vicjax._mjx import mjx

# Two boxes resting on a plane and on each other, slightly interpenetrating: many contacts,
# a few Newton iterations to converge.
SCENE = """
<mujoco>
  <option timestep="0.002" solver="{solver}" iterations="{iterations}" ls_iterations="8" cone="pyramidal"/>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.099"><freejoint/><geom type="box" size="0.1 0.1 0.1" mass="1"/></body>
    <body pos="0.02 0.01 0.297"><freejoint/><geom type="box" size="0.1 0.08 0.1" mass="0.5"/></body>
  </worldbody>
</mujoco>
"""


def _model(solver="Newton", iterations=6):
    return mujoco.MjModel.from_xml_string(SCENE.format(solver=solver, iterations=iterations))


def _batch(m):
    """Three states: at rest in contact, pushed (qvel), and with a random velocity kick."""
    d0 = mjx.make_data(m)
    rng = np.random.default_rng(0)
    qvel = np.zeros((3, m.nv), np.float32)
    qvel[1, 2] = -0.5
    qvel[2] = rng.normal(0, 0.3, m.nv)
    return jax.vmap(lambda v: d0.replace(qvel=jnp.asarray(v)))(qvel)


# Newton at the scenes' cap of 6 with the scan runs in CI; the unrolled loop, the cap-reached and CG
# cases (one, two and two more compiles, ~60 s of a CI worker for an opt-in option measured slower on
# CPU and GPU) are `slow`.
@pytest.mark.parametrize("solver,iterations,modes", [
    ("Newton", 6, (True,)),
    pytest.param("Newton", 6, ("unrolled",), marks=pytest.mark.slow),
    pytest.param("Newton", 2, (True,), marks=pytest.mark.slow),
    pytest.param("CG", 8, (True,), marks=pytest.mark.slow)])
def test_fixed_trip_step_matches_mjx(solver, iterations, modes):
    m = mjx.put_model(_model(solver, iterations))
    d = _batch(m)

    def run(d):  # a few steps, so warm starts and contacts change
        return jax.lax.fori_loop(0, 4, lambda _, d: mjx.step(m, d), d)

    stock = jax.jit(jax.vmap(run))(d)
    for mode in modes:
        with _newton.fixed_trip_solver(mode):
            fixed = jax.jit(jax.vmap(run))(d)
        for name in ("qacc", "qvel", "qpos", "qfrc_constraint"):
            a, b = np.asarray(getattr(stock, name)), np.asarray(getattr(fixed, name))
            assert np.all(np.isfinite(b)), (mode, name)
            # the same iterations in another program: equal up to float32 rounding
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, float(np.max(np.abs(a)))),
                                       err_msg=f"{mode}: {name}")
        # the solver really ran in contact: non-zero constraint forces on every state
        assert np.all(np.max(np.abs(np.asarray(fixed.qfrc_constraint)), axis=-1) > 1e-3), mode


def test_fixed_trip_solver_restores_mjx_and_is_a_noop_when_disabled():
    from mujoco.mjx._src import solver
    original = solver.solve
    with _newton.fixed_trip_solver(False):
        assert solver.solve is original
    with _newton.fixed_trip_solver():
        assert solver.solve is _newton.solve_fixed_trips
        with _newton.fixed_trip_solver():  # re-entrant
            assert solver.solve is _newton.solve_fixed_trips
        assert solver.solve is _newton.solve_fixed_trips
    assert solver.solve is original
    with _newton.fixed_trip_solver("unrolled"):
        assert solver.solve is not original
    assert solver.solve is original
    for bad in ("scan", 1, 0, None):
        with pytest.raises(ValueError, match="mode must be one of"):
            with _newton.fixed_trip_solver(bad):
                pass
    assert solver.solve is original
    with pytest.raises(ZeroDivisionError):
        with _newton.fixed_trip_solver():
            1 / 0
    assert solver.solve is original


def test_unsupported_mjx_version_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(_newton, "_mjx_version", lambda: "9.9.1")
    with pytest.raises(RuntimeError, match=r"mujoco-mjx 9\.9\.1.*solver_fixed_trips=False"):
        with _newton.fixed_trip_solver():
            pass
    from vicjax.sim import make_env
    with pytest.raises(RuntimeError, match="solver_fixed_trips"):
        make_env("peg", T=2, solver_fixed_trips=True)


def test_env_option_is_checked():
    from vicjax.sim import make_env
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="solver_fixed_trips must be False, True or 'unrolled'"):
            make_env("peg", T=2, solver_fixed_trips=bad)
    assert make_env("peg", T=2, solver_fixed_trips=True).solver_fixed_trips is True
    assert make_env("peg", T=2, solver_fixed_trips="unrolled").solver_fixed_trips == "unrolled"


def _primitives(jaxpr, out=None):
    """Names of every primitive in ``jaxpr`` and its sub-jaxprs (scan / cond / while bodies)."""
    out = [] if out is None else out
    for eqn in jaxpr.eqns:
        out.append(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _primitives(inner, out)
    return out


def test_env_rollout_has_no_data_dependent_loop_with_fixed_trips():
    """``peg``'s rollout with ``solver_fixed_trips=True`` traces without a while loop; MJX's own
    step has one (its Newton loop; shown on the two-box scene, as tracing ``peg`` twice costs
    ~20 s of a CI worker)."""
    from vicjax.mdgps import init_local_controller, lg_policy_fn
    from vicjax.sim import make_env
    m = mjx.put_model(_model())
    stock = jax.make_jaxpr(lambda d: mjx.step(m, d))(mjx.make_data(m))
    with _newton.fixed_trip_solver():
        fixed_step = jax.make_jaxpr(lambda d: mjx.step(m, d))(mjx.make_data(m))
    assert _primitives(stock.jaxpr).count("while") >= 1  # MJX's Newton loop
    assert _primitives(fixed_step.jaxpr).count("while") == 0
    env = make_env("peg", T=1, solver_fixed_trips=True)
    cond = env.make_condition()
    lg = init_local_controller(env, cond, 1, 1.0)
    jaxpr = jax.make_jaxpr(lambda k: env.rollout(lg_policy_fn, lg, k, 2, cond))(jax.random.key(0))
    assert _primitives(jaxpr.jaxpr).count("while") == 0
