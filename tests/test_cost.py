"""vicjax.cost against a float64 closed form written from the formulas, and finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax.cost import CostConfig, PointCostTerm, make_step_cost, point_indices, quadratic_expansion, ramp_multiplier, trajectory_costs

T, dX, dU = 7, 12, 3
IDX = np.array([0, 1, 2, 4, 5, 6, 8, 9, 10])
CFG = CostConfig(
    terms=(PointCostTerm(l1=0.3, l2=2.0, alpha=1e-2, ramp="linear", final_mult=3.0),
           PointCostTerm(l1=1.0, l2=0.5, alpha=1e-3, ramp="final_only", final_mult=10.0)),
    point_weights=(1.0, 2.0, 0.5, 1.0, 1.0, 3.0, 1.0, 0.2, 1.0),
    action_weight=0.1,
)


def _ref_cost(cfg, x, u, t, target, idx, u_ref=None):
    """Float64 step cost, value / gradient / Hessian over y = [x; u] from the closed form."""
    du = u if u_ref is None else u - u_ref
    wp = np.asarray(cfg.point_weights)
    z = wp * (x[idx] - target[idx])
    val, g_p, H_p = 0.0, np.zeros(9), np.zeros((9, 9))
    for term in cfg.terms:
        r = ramp_multiplier(term.ramp, T, term.final_mult)[t]
        s = np.sqrt(term.alpha + z @ z)
        val += r * (0.5 * term.l2 * z @ z + term.l1 * s)
        g_p += r * (term.l2 * wp * z + term.l1 * wp * z / s)
        H_p += r * (term.l2 * np.diag(wp**2) + term.l1 * np.diag(wp) @ (np.eye(9) / s - np.outer(z, z) / s**3) @ np.diag(wp))
    val += 0.5 * cfg.action_weight * du @ du
    g = np.zeros(dX + dU)
    H = np.zeros((dX + dU, dX + dU))
    g[idx] = g_p
    H[np.ix_(idx, idx)] = H_p
    g[dX:] = cfg.action_weight * du
    H[dX:, dX:] = cfg.action_weight * np.eye(dU)
    return val, g, H


def test_ramps():
    np.testing.assert_allclose(ramp_multiplier("constant", 4, 2.0), [1, 1, 1, 2])
    np.testing.assert_allclose(ramp_multiplier("linear", 4), [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(ramp_multiplier("quadratic", 4, 10.0), [1 / 16, 0.25, 9 / 16, 10.0])
    np.testing.assert_allclose(ramp_multiplier("final_only", 4, 10.0), [0, 0, 0, 10.0])
    with pytest.raises(ValueError, match="ramp"):
        ramp_multiplier("cubic", 4)


@pytest.mark.parametrize("with_ref", [False, True], ids=["u_ref zero", "u_ref given"])
def test_step_cost_and_expansion_match_closed_form(x64, with_ref):
    rng = np.random.default_rng(0)
    N = 5
    x = rng.normal(size=(N, T, dX)) * 0.3
    u = rng.normal(size=(N, T, dU))
    target = rng.normal(size=dX) * 0.1
    u_ref = rng.normal(size=dU) * 3.0 if with_ref else None
    step_cost = make_step_cost(CFG, target, IDX, T, u_ref)
    costs = np.asarray(jax.jit(lambda x, u: trajectory_costs(step_cost, x, u))(x, u))
    qc, cc, ls = jax.jit(lambda x, u: quadratic_expansion(step_cost, x, u))(x, u)
    Cm_ref = np.zeros((T, dX + dU, dX + dU))
    cv_ref = np.zeros((T, dX + dU))
    cc_ref = np.zeros(T)
    for t in range(T):
        for n in range(N):
            val, g, H = _ref_cost(CFG, x[n, t], u[n, t], t, target, IDX, u_ref)
            y = np.concatenate([x[n, t], u[n, t]])
            assert abs(costs[n, t] - val) <= 1e-12 * max(1.0, abs(val))
            assert abs(float(ls[n, t]) - val) <= 1e-12 * max(1.0, abs(val))
            Cm_ref[t] += H / N
            cv_ref[t] += (g - H @ y) / N
            cc_ref[t] += (val - g @ y + 0.5 * y @ H @ y) / N
    np.testing.assert_allclose(np.asarray(qc.Cm), Cm_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(qc.cv), cv_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cc), cc_ref, rtol=1e-10, atol=1e-12)
    # The Hessians of the convex cost are PSD.
    assert np.linalg.eigvalsh(np.asarray(qc.Cm)).min() >= -1e-12


def test_expansion_is_exact_second_order_taylor(x64):
    """N = 1: the expansion reproduces the cost at the sample and matches finite differences nearby."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1, T, dX)) * 0.2
    u = rng.normal(size=(1, T, dU))
    target = np.zeros(dX)
    step_cost = make_step_cost(CFG, target, IDX, T)
    qc, cc, _ = jax.jit(quadratic_expansion, static_argnums=0)(step_cost, x, u)  # jitted: see the weights test
    t = T - 1
    y0 = np.concatenate([x[0, t], u[0, t]])
    quad = lambda y: 0.5 * y @ np.asarray(qc.Cm[t]) @ y + np.asarray(qc.cv[t]) @ y + float(cc[t])  # noqa: E731
    f = lambda y: float(step_cost(jnp.asarray(y[:dX]), jnp.asarray(y[dX:]), t))  # noqa: E731
    assert abs(quad(y0) - f(y0)) <= 1e-10 * abs(f(y0))
    # central second differences along random directions: d^2 f = v' Cm v
    for _ in range(3):
        v = rng.normal(size=dX + dU)
        h = 1e-4
        fd2 = (f(y0 + h * v) - 2 * f(y0) + f(y0 - h * v)) / h**2
        assert abs(fd2 - v @ np.asarray(qc.Cm[t]) @ v) <= 1e-4 * max(1.0, abs(fd2))
        fd1 = (f(y0 + h * v) - f(y0 - h * v)) / (2 * h)
        grad = np.asarray(qc.Cm[t]) @ y0 + np.asarray(qc.cv[t])
        assert abs(fd1 - grad @ v) <= 1e-6 * max(1.0, abs(fd1))


def test_default_cost_is_the_reference_example():
    cfg = CostConfig()
    assert cfg.terms[0].l1 == 0.1 and cfg.terms[0].l2 == 10.0 and cfg.terms[0].ramp == "constant"
    assert cfg.terms[1].ramp == "final_only" and cfg.terms[1].final_mult == 10.0
    # float32 works and is finite at the target (the sqrt is smoothed by alpha)
    step_cost = make_step_cost(cfg, np.zeros(dX), IDX, T)
    g = jax.grad(step_cost)(jnp.zeros(dX, jnp.float32), jnp.zeros(dU, jnp.float32), T - 1)
    assert np.all(np.isfinite(np.asarray(g)))


def test_point_indices_survive_a_float64_jit():
    """The step cost jitted under ``jax.enable_x64``, then differentiated eagerly in float32 mode
    (JAX 0.10.2 failed here with int64 point indices: see ``point_indices``)."""
    step_cost = make_step_cost(CFG, np.zeros(dX), IDX, T)
    assert point_indices(IDX, dX).dtype == np.int32
    with jax.enable_x64(True):
        jax.jit(step_cost, static_argnums=2)(np.zeros(dX), np.zeros(dU), 3)
    g = jax.grad(make_step_cost(CFG, np.zeros(dX), IDX, T))(jnp.zeros(dX, jnp.float32), jnp.zeros(dU, jnp.float32), T - 1)
    assert g.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(g)))


def test_bad_input():
    with pytest.raises(ValueError, match="9 state entries"):
        point_indices(slice(0, 6), dX)
    with pytest.raises(ValueError, match="out of range"):
        point_indices(list(range(8)) + [99], dX)
    with pytest.raises(ValueError, match="ramp"):
        PointCostTerm(ramp="cubic")
    with pytest.raises(ValueError, match="point_weights"):
        CostConfig(point_weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="action_ref"):
        CostConfig(action_ref="preload")
    bad_ref = make_step_cost(CostConfig(), np.zeros(dX), IDX, T, u_ref=np.zeros(dU + 1))
    with pytest.raises(ValueError, match="u_ref"):
        bad_ref(np.zeros(dX), np.zeros(dU), 0)
    step_cost = make_step_cost(CostConfig(), np.zeros(dX), IDX, T)
    with pytest.raises(ValueError, match="u:"):
        quadratic_expansion(step_cost, np.zeros((2, T, dX)), np.zeros((3, T, dU)))


# ------------------------------------------------------------- points="axis" (yaw-blind)


def _axis_ref(cfg, x, t, target, idx):
    """Float64 value of the 'axis' step cost (no action penalty) from its formula."""
    def axis_points(p9):
        p0, p1, p2 = p9[0:3], p9[3:6], p9[6:9]
        a, b = p1 - p0, p2 - p0
        return np.concatenate([p0, p0 + np.cross(a, b) / np.linalg.norm(a)])
    d = axis_points(x[idx]) - axis_points(target[idx])
    dd = 1.5 * d @ d
    val = 0.0
    for term in cfg.terms:
        r = ramp_multiplier(term.ramp, T, term.final_mult)[t]
        val += r * (0.5 * term.l2 * dd + term.l1 * np.sqrt(term.alpha + dd))
    return val


def _tool_state(p0, R, r=0.05, rng=None):
    x = np.zeros(dX) if rng is None else rng.normal(size=dX)
    x[IDX] = np.concatenate([p0, p0 + r * R[:, 0], p0 + r * R[:, 1]])
    return x


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_axis_points_cost_matches_formula_and_ignores_yaw(x64):
    rng = np.random.default_rng(3)
    cfg = CostConfig(terms=CFG.terms, action_weight=0.0, points="axis")
    plane = CostConfig(terms=CFG.terms, action_weight=0.0)
    R0 = _rot(rng.normal(size=3), 0.7)
    target = _tool_state(np.array([0.1, -0.2, 0.3]), R0)
    cost = make_step_cost(cfg, target, IDX, T)
    cost_plane = make_step_cost(plane, target, IDX, T)
    for t in range(T):
        x = _tool_state(rng.normal(size=3) * 0.01 + target[IDX][:3], _rot(rng.normal(size=3), 0.3) @ R0, rng=rng)
        assert float(cost(x, np.zeros(dU), t)) == pytest.approx(_axis_ref(cfg, x, t, target, IDX), rel=1e-12)
        # a turn about the tool axis changes nothing; the plane points see it
        z = R0[:, 2]
        turned = _tool_state(target[IDX][:3], _rot(z, 0.6) @ R0)
        assert float(cost(turned, np.zeros(dU), t)) == pytest.approx(float(cost(target, np.zeros(dU), t)), rel=1e-12)
        assert float(cost_plane(turned, np.zeros(dU), t)) > 1.1 * float(cost_plane(target, np.zeros(dU), t))
        # a pure translation costs what it costs with the plane points (the 3/2 scale)
        moved = _tool_state(target[IDX][:3] + rng.normal(size=3) * 0.01, R0)
        assert float(cost(moved, np.zeros(dU), t)) == pytest.approx(float(cost_plane(moved, np.zeros(dU), t)), rel=1e-10)
    # its gradient, by autodiff, against central differences of the float64 formula
    x = _tool_state(target[IDX][:3] + 0.003, _rot([1.0, 0.2, 0.0], 0.2) @ R0, rng=rng)
    g = np.asarray(jax.grad(cost)(x, np.zeros(dU), T - 1))
    h = 1e-6
    fd = np.array([(_axis_ref(cfg, x + h * e, T - 1, target, IDX) - _axis_ref(cfg, x - h * e, T - 1, target, IDX)) / (2 * h)
                   for e in np.eye(dX)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_axis_points_config_errors():
    with pytest.raises(ValueError, match="points must be 'plane' or 'axis'"):
        CostConfig(points="four")
    with pytest.raises(ValueError, match="leave them None with points='axis'"):
        CostConfig(points="axis", point_weights=(1.0,) * 9)


def test_expansion_with_weights_leaves_samples_out(x64):
    """quadratic_expansion(weights=...): weight 0 drops a sample (a NaN one too) from the averages, exactly
    the expansion of the others; a function of the per-sample costs picks the weights; all-ones weights
    are the unweighted expansion to rounding; the per-sample costs are every sample's."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, T, dX)) * 0.3
    u = rng.normal(size=(4, T, dU))
    step_cost = make_step_cost(CFG, rng.normal(size=dX) * 0.1, IDX, T)
    x_bad = x.copy()
    x_bad[1, 2:] = np.nan
    keep = jnp.array([1.0, 0.0, 1.0, 1.0])
    # jitted (one compile per signature: 4 here, the all-ones call reuses the first) rather than
    # dispatched op by op, which compiles every primitive of the Hessians on its own (~2x slower)
    expand = jax.jit(quadratic_expansion, static_argnums=0)
    by_fn = jax.jit(quadratic_expansion, static_argnums=(0, 3))
    qc, cc, ls = expand(step_cost, x_bad, u, keep)
    qr, cr, _ = expand(step_cost, x[[0, 2, 3]], u[[0, 2, 3]])
    np.testing.assert_allclose(np.asarray(qc.Cm), np.asarray(qr.Cm), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(qc.cv), np.asarray(qr.cv), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(cc), np.asarray(cr), rtol=1e-12, atol=1e-14)
    assert ls.shape == (4, T) and np.isnan(np.asarray(ls)[1]).any()
    by_cost = by_fn(step_cost, x_bad, u, lambda c: jnp.isfinite(jnp.sum(c, -1)).astype(c.dtype))
    np.testing.assert_array_equal(np.asarray(by_cost[0].Cm), np.asarray(qc.Cm))
    plain, ones = expand(step_cost, x, u), expand(step_cost, x, u, jnp.ones(4))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(ones)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-15)


def test_module_docstring_example_runs():
    import doctest

    import vicjax.cost as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
