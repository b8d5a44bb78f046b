"""vicjax.mdgps on the linear test system: the step-size rule, the initial controllers, the
iteration-0 policy fit, non-PD recovery of the C-step, one compilation over three iterations,
vmap over seeds, and convergence to the LQR optimum (float64 closed form)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vicjax import ilqg
from vicjax.cost import CostConfig, PointCostTerm, make_step_cost, quadratic_expansion, trajectory_costs
from vicjax.envs import LinearPointMass
from vicjax.mdgps import (
    GoalRelative,
    MDGPSConfig,
    MDGPSConstants,
    new_mult,
    update_step_mult,
    action_refs,
    goal_relative_fn,
    goal_state,
    retarget,
    c_step,
    init_local_controller,
    lg_policy_fn,
    linearise_policy,
    make_train,
    select_reference,
    network_policy_fn,
    outlier_mask,
    replay_add,
    s_step,
    s_step_data,
    step_size,
)
from vicjax.policy import PolicyConfig, fit_standardisation, init_policy, kl_loss, make_net, policy_mean
from vicjax.types import LinearGaussianDynamics, QuadraticCost

T = 30
ENV = LinearPointMass(T=T, x0_std=0.05)
QUAD_COST = CostConfig(terms=(PointCostTerm(l1=0.0, l2=10.0),), action_weight=1e-2)
BASE = dict(cost=QUAD_COST, em_iters=10, buffer_size=8, sgd_steps=1500, policy=PolicyConfig(hidden=(32, 32)))


# ------------------------------------------------------------------ float64 LQR reference


def _true_quadratic_cost(env, cost_cfg):
    with jax.enable_x64(True):
        sc = make_step_cost(cost_cfg, env.target_x, env.point_index, env.T)
        qc, cc, _ = quadratic_expansion(sc, jnp.zeros((1, env.T, env.dX)), jnp.zeros((1, env.T, env.dU)))
        return np.asarray(qc.Cm), np.asarray(qc.cv), np.asarray(cc)


def lqr_reference(env, cost_cfg, cond=None):
    """Finite-horizon LQR of the true system (float64): gains and an exact expected-cost evaluator."""
    A, B, W = env.linear_model()
    C, c, cc = _true_quadratic_cost(env, cost_cfg)
    dX, dU = env.dX, env.dU
    x0 = np.asarray(env.x0_mean(env.default_condition() if cond is None else cond), np.float64)
    S0 = env.x0_cov()
    F = np.hstack([A, B])
    Vxx, vx = np.zeros((dX, dX)), np.zeros(dX)
    K, k = np.zeros((env.T, dU, dX)), np.zeros((env.T, dU))
    for t in reversed(range(env.T)):
        Q = C[t] + F.T @ Vxx @ F
        q = c[t] + F.T @ vx
        K[t] = -np.linalg.solve(Q[dX:, dX:], Q[dX:, :dX])
        k[t] = -np.linalg.solve(Q[dX:, dX:], q[dX:])
        Vxx = Q[:dX, :dX] + Q[:dX, dX:] @ K[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
        vx = q[:dX] + Q[:dX, dX:] @ k[t]

    def expected_cost(K, k):
        mu, S, total = x0.copy(), S0.copy(), 0.0
        for t in range(env.T):
            G = np.vstack([np.eye(dX), K[t]])
            m_xu = np.concatenate([mu, K[t] @ mu + k[t]])
            total += 0.5 * np.trace(C[t] @ G @ S @ G.T) + 0.5 * m_xu @ C[t] @ m_xu + c[t] @ m_xu + cc[t]
            Acl = A + B @ K[t]
            mu, S = A @ mu + B @ (K[t] @ mu + k[t]), Acl @ S @ Acl.T + W
        return total

    return K, k, expected_cost


# ------------------------------------------------------------------ pieces


def test_new_mult_and_step_mult():
    # pred / (2 max(1e-4, pred - act)), clipped to [0.1, 5]
    assert float(new_mult(1.0, 0.0)) == pytest.approx(0.5)
    assert float(new_mult(1.0, 0.5)) == pytest.approx(1.0)
    assert float(new_mult(1.0, -1.0)) == pytest.approx(0.25)
    assert float(new_mult(1.0, 1.0)) == pytest.approx(5.0)  # actual >= predicted: clipped
    assert float(new_mult(1.0, -100.0)) == pytest.approx(0.1)
    assert float(new_mult(0.3, 0.2)) == pytest.approx(1.5)
    np.testing.assert_allclose(new_mult(jnp.array([1.0, 1.0]), jnp.array([0.0, 0.5])), [0.5, 1.0], rtol=1e-6)
    assert float(update_step_mult(2.0, 1.0, 0.5)) == pytest.approx(2.0)
    assert float(update_step_mult(4.0, 1.0, 1.0)) == pytest.approx(10.0)
    assert float(update_step_mult(0.05, 1.0, -100.0)) == pytest.approx(0.01)
    assert float(update_step_mult(1.0, 1.0, 1.0, max_step_mult=3.0)) == pytest.approx(3.0)
    assert float(jax.jit(new_mult)(1.0, 0.0)) == pytest.approx(0.5)


def test_step_size_rule():
    """new_mult = pred / (2 max(1e-4, pred - act)) in [0.1, 5]; step_mult clipped to [min, max]."""
    f = lambda m, prev, pred, act: float(step_size(jnp.float32(m), prev, pred, act, 0.5, 3.0))  # noqa: E731
    assert f(1.0, 10.0, 6.0, 8.0) == pytest.approx(1.0)  # pred 4, act 2: 4 / (2 * 2)
    assert f(1.0, 10.0, 6.0, 9.0) == pytest.approx(4 / 6)  # act 1: 4 / (2 * 3)
    assert f(1.0, 10.0, 6.0, 12.0) == pytest.approx(0.5)  # got worse: 4 / 12 -> clip at min_step_mult
    assert f(2.0, 10.0, 6.0, 5.0) == pytest.approx(3.0)  # better than predicted: x5 -> clip at 3
    assert f(1.0, 10.0, 6.0, 6.0) == pytest.approx(3.0)  # exactly as predicted: 4 / 2e-4 -> 5 -> 3
    assert f(2.0, 10.0, 8.0, 9.0) == pytest.approx(2.0)  # pred 2, act 1: x1


def test_initial_local_controller_is_pd_about_the_start():
    cond = ENV.default_condition()
    lg = init_local_controller(ENV, cond, T, init_var=1.0)
    x0 = ENV.x0_mean(cond)
    np.testing.assert_allclose(np.asarray(lg.K[0] @ x0 + lg.k[0]), 0.0, atol=1e-6)  # holds at the start
    dx = jnp.zeros(ENV.dX).at[0].set(0.1).at[3].set(0.2)
    np.testing.assert_allclose(np.asarray(lg.K[5] @ (x0 + dx) + lg.k[5]), [-10 * 0.1 - 5 * 0.2, 0, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(lg.cov), np.broadcast_to(np.eye(3), (T, 3, 3)))
    np.testing.assert_allclose(np.asarray(lg.inv_cov), np.broadcast_to(np.eye(3), (T, 3, 3)))
    # an environment whose initial controller is zero, without action scales: variance init_var
    @dataclasses.dataclass(frozen=True)
    class Bare:
        dX: int = 4
        dU: int = 2
        action_std = None

        def x0_mean(self, cond):
            return jnp.ones(4)

        def init_controller(self, cond):
            return jnp.zeros((2, 4)), jnp.zeros(2)

    lg = init_local_controller(Bare(), None, 5, init_var=0.5)
    assert float(jnp.abs(lg.K).max()) == 0 and float(jnp.abs(lg.k).max()) == 0
    np.testing.assert_allclose(np.asarray(lg.chol[0]), np.sqrt(0.5) * np.eye(2), rtol=1e-6)
    # per-action scales (newtons vs newton-metres): cov = init_var diag(std^2), chol and precision consistent
    lg = init_local_controller(Bare(), None, 5, init_var=0.5, action_std=(0.1, 0.02))
    var = 0.5 * np.array([0.1, 0.02]) ** 2
    np.testing.assert_allclose(np.asarray(lg.cov[3]), np.diag(var), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lg.chol[3] @ lg.chol[3].T), np.diag(var), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(lg.inv_cov[3]), np.diag(1 / var), rtol=1e-5)
    with pytest.raises(ValueError, match="action_std"):
        init_local_controller(Bare(), None, 5, init_var=0.5, action_std=(0.1, 0.2, 0.3))


def test_action_refs_follow_the_initial_controllers_constant_action():
    @dataclasses.dataclass(frozen=True)
    class Pushed:  # an environment whose initial controller pushes with a per-condition action
        dU: int = 2

        def init_controller(self, cond):
            return jnp.zeros((2, 4)), jnp.stack([cond, -2.0 * cond])

    conds = jnp.array([1.0, 3.0])
    np.testing.assert_array_equal(np.asarray(action_refs(CostConfig(action_ref="init"), Pushed(), conds)),
                                  [[1.0, -2.0], [3.0, -6.0]])
    np.testing.assert_array_equal(np.asarray(action_refs(CostConfig(), Pushed(), conds)), np.zeros((2, 2)))

    @dataclasses.dataclass(frozen=True)
    class Bare:  # a zero initial controller: nothing to measure from but zero
        dU: int = 3

        def init_controller(self, cond):
            return jnp.zeros((3, 4)), jnp.zeros(3)

    np.testing.assert_array_equal(np.asarray(action_refs(CostConfig(action_ref="init"), Bare(), conds)), np.zeros((2, 3)))


def test_iteration0_policy_fit():
    """The catch-up S-step: the network reproduces the initial controller on its samples,
    its variance is the controller's (1 / mean P_jj), and its linearisation recovers K0, k0."""
    cond = ENV.default_condition()
    lg = init_local_controller(ENV, cond, T, init_var=1.0)
    samples = ENV.rollout(lg_policy_fn, lg, jax.random.key(0), 8, cond)
    cfg = PolicyConfig(hidden=(32, 32))
    net = make_net(cfg, ENV.dU)
    params = init_policy(cfg, jax.random.key(1), ENV.dX, ENV.dU, init_var=3.0)
    params = fit_standardisation(params, samples.x.reshape(-1, ENV.dX), samples.ft.reshape(-1, 6))
    opt = optax.adam(1e-3)
    stack = lambda tree: jax.tree.map(lambda a: a[None], tree)  # noqa: E731
    data = s_step_data(stack(lg), stack(samples))
    fit = jax.jit(lambda p, o, k: s_step(net, opt, p, o, data, k, 2000, 25, 1e-4))
    params, _, loss = fit(params, opt.init(params.net), jax.random.key(2))
    u_net = policy_mean(net, params, samples.x, samples.ft)
    u_lg = jnp.einsum("tux,ntx->ntu", lg.K, samples.x) + lg.k
    scale = float(jnp.sqrt(jnp.mean(u_lg**2)))
    rms = float(jnp.sqrt(jnp.mean((u_net - u_lg) ** 2)))
    assert rms < 0.05 * scale, (rms, scale)
    np.testing.assert_allclose(np.asarray(params.var), 1.0, rtol=1e-6)
    assert float(loss) < 0.01
    lin = jax.jit(lambda p, x, f: linearise_policy(net, p, x, f, 1.0))(params, samples.x, samples.ft)
    u_lin = jnp.einsum("tux,ntx->ntu", lin.K, samples.x) + lin.k
    lin_err = float(jnp.sqrt(jnp.mean((u_lin - u_lg) ** 2)))
    # u_lin is a (prior-regularised, per-step) least-squares linear fit of u_net, and u_lg is
    # linear, so |u_lin - u_net| <= |u_lg - u_net| = rms and |u_lin - u_lg| <= 2 rms (triangle
    # inequality; 10% slack for the prior's pull); and small in absolute terms.
    assert lin_err <= 2.2 * rms, (lin_err, rms)
    assert lin_err < 0.08 * scale, (lin_err, scale)
    # the linearised covariance is the network's variance plus a small residual
    np.testing.assert_allclose(np.asarray(jnp.diagonal(lin.cov, axis1=-2, axis2=-1)), 1.0, atol=0.05)


def test_goal_relative_pieces():
    """GoalRelative runs its inner policy on x - goal + origin; retarget rebinds only
    GoalRelative parameters; s_step_data and linearise_policy with goals are the absolute-state
    versions of a network whose standardisation mean moved by the goal (an identity)."""
    cond = ENV.default_condition()
    lg = init_local_controller(ENV, cond, T, init_var=1.0)
    rng = np.random.default_rng(0)
    lg = lg._replace(K=jnp.asarray(rng.normal(size=lg.K.shape), jnp.float32))
    x = jnp.asarray(rng.normal(size=(ENV.dX,)), jnp.float32)
    eps = jnp.asarray(rng.normal(size=(ENV.dU,)), jnp.float32)
    home = goal_state(ENV, cond)
    np.testing.assert_array_equal(np.asarray(home), np.asarray(ENV.target_x, np.float32))
    delta = jnp.asarray(rng.normal(size=(ENV.dX,)), jnp.float32)
    fn = goal_relative_fn(lg_policy_fn)
    p = GoalRelative(lg, home, home)
    np.testing.assert_allclose(np.asarray(fn(p, x, None, 3, eps)), np.asarray(lg_policy_fn(lg, x, None, 3, eps)), rtol=1e-6)
    moved = retarget(p, home + delta)  # the goal moved by delta: the controller acts on x - delta
    np.testing.assert_allclose(np.asarray(fn(moved, x, None, 3, eps)),
                               np.asarray(lg_policy_fn(lg, x - delta, None, 3, eps)), rtol=1e-5, atol=1e-5)
    assert retarget(lg, home + delta) is lg  # anything else is left as it is
    # network side
    samples = ENV.rollout(lg_policy_fn, init_local_controller(ENV, cond, T, 1.0), jax.random.key(0), 4, cond)
    cfg = PolicyConfig(hidden=(16,))
    net = make_net(cfg, ENV.dU)
    params = init_policy(cfg, jax.random.key(1), ENV.dX, ENV.dU)
    params = fit_standardisation(params, samples.x.reshape(-1, ENV.dX), samples.ft.reshape(-1, 6))
    g = jnp.asarray(rng.normal(size=(ENV.dX,)), jnp.float32)
    stack = lambda tree: jax.tree.map(lambda a: a[None], tree)  # noqa: E731
    x_rel, ft, u_tgt, prec = s_step_data(stack(lg), stack(samples), g[None])
    x_abs, _, u_abs, _ = s_step_data(stack(lg), stack(samples))
    np.testing.assert_allclose(np.asarray(x_rel), np.asarray(x_abs - g), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(u_tgt), np.asarray(u_abs))  # targets of the absolute state
    with jax.enable_x64(True):  # 4 samples in 15 dimensions: a float32 regression amplifies rounding
        f64 = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tree)  # noqa: E731
        p64, x64, ft64, g64 = f64(params), f64(samples.x), f64(samples.ft), f64(g)
        lin_rel = linearise_policy(net, p64, x64, ft64, 1.0, "pooled", goal=g64)
        lin_ref = linearise_policy(net, p64._replace(x_mean=p64.x_mean + g64), x64, ft64, 1.0, "pooled")
        for a, b in zip(lin_rel, lin_ref):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9)


@dataclasses.dataclass(frozen=True)
class _GoalMovesWithStart(LinearPointMass):
    """The linear system with a goal per condition: each condition's goal sits as far from the
    default goal as its start from the default start, so every condition is the same problem
    relative to its goal (F/T off: the spring reads the absolute position)."""

    def target_x_for(self, cond):
        d = jnp.asarray(cond, jnp.float32) - jnp.asarray(self.start, jnp.float32)
        return jnp.asarray(self.target_x, jnp.float32) + jnp.concatenate([d, jnp.zeros(3), jnp.tile(d, 3)])


def test_goal_relative_network_follows_a_moved_goal():
    """MDGPS with PolicyConfig.goal_relative on two conditions with different goals: the network,
    bound to the goal of a third, unseen condition, is near the LQR optimum there (the same
    problem relative to its goal); bound to a training condition's goal instead, it misses."""
    env = _GoalMovesWithStart(T=T, x0_std=0.05, ft_gain=0.0)
    s0 = np.asarray(env.start)
    conds = jnp.asarray(s0 + np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.05]]), jnp.float32)
    cfg = MDGPSConfig(**{**BASE, "policy": PolicyConfig(hidden=(32, 32), goal_relative=True)})
    init, step = make_train(cfg, env, conditions=conds)
    state = init(jax.random.key(0))
    for i in range(10):
        state, m = step(state, jax.random.key(200 + i))
        assert bool(m["cstep_ok"])
    K_opt, k_opt, expected_cost = lqr_reference(env, QUAD_COST)  # the default condition's problem
    opt = expected_cost(K_opt, k_opt)
    unseen = jnp.asarray(s0 + np.array([-0.15, 0.2, -0.1]), jnp.float32)
    fn = goal_relative_fn(network_policy_fn(cfg, env))
    params = GoalRelative(state.policy, jnp.zeros((env.dX,)), goal_state(env, unseen))

    sc = make_step_cost(QUAD_COST, np.asarray(goal_state(env, unseen)), env.point_index, T)

    @jax.jit  # one compile for both evaluations
    def mean_cost(p):
        s = env.rollout(fn, p, jax.random.key(9), 64, unseen, noise_scale=0.0)
        return jnp.mean(jnp.sum(trajectory_costs(sc, s.x, s.u), -1))

    told = float(mean_cost(params))
    stale = float(mean_cost(retarget(params, goal_state(env, conds[1]))))
    print(f"LQR optimum {opt:.4f}; goal-relative network at an unseen goal {told:.4f}, bound to a training goal {stale:.4f}")
    assert told <= 1.10 * opt, (told, opt)
    assert stale > 3 * opt, (stale, opt)


def _kl_loss_f64(mu, u, prec, w=None, decay=0.0):
    r = np.asarray(u, np.float64) - np.asarray(mu, np.float64)
    q = np.einsum("bi,bij,bj->b", r, np.asarray(prec, np.float64), r)
    w = np.ones(len(q)) if w is None else np.asarray(w, np.float64)
    keep = w > 0
    return 0.5 * np.sum(w[keep] * q[keep]) / np.sum(w) + decay


def _decay_f64(params, wd):
    leaves = jax.tree_util.tree_flatten_with_path(params.net)[0]
    return 0.5 * wd * sum(np.sum(np.asarray(l, np.float64) ** 2) for p, l in leaves if "kernel" in jax.tree_util.keystr(p))


def test_kl_loss_row_weights_match_float64():
    """kl_loss(weights): sum_b w_b r'Pr / (2 sum w) + decay; zero-weight rows ignored even if they hold NaN."""
    rng = np.random.default_rng(3)
    cfg = PolicyConfig(hidden=(8,))
    net = make_net(cfg, 2)
    params = init_policy(cfg, jax.random.key(0), 5, 2)
    x, ft = rng.normal(size=(7, 5)).astype(np.float32), rng.normal(size=(7, 6)).astype(np.float32)
    u = rng.normal(size=(7, 2)).astype(np.float32)
    L = rng.normal(size=(7, 2, 2))
    prec = (L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(2)).astype(np.float32)
    w = np.array([1.0, 0.5, 2.0, 0.0, 1.0, 0.0, 3.0], np.float32)
    mu = policy_mean(net, params, x, ft)
    dec = _decay_f64(params, 1e-2)
    u_bad = u.copy()
    u_bad[3] = np.nan  # a zero-weight row
    got = float(kl_loss(net, params, x, ft, u_bad, prec, 1e-2, weights=w))
    np.testing.assert_allclose(got, _kl_loss_f64(mu, u, prec, w, dec), rtol=1e-5)
    np.testing.assert_allclose(float(kl_loss(net, params, x, ft, u, prec, 1e-2, weights=np.ones(7, np.float32))),
                               float(kl_loss(net, params, x, ft, u, prec, 1e-2)), rtol=1e-6)
    np.testing.assert_allclose(float(kl_loss(net, params, x, ft, u, prec)), _kl_loss_f64(mu, u, prec), rtol=1e-5)


def test_replay_ring_buffer():
    """Slot i % R holds iteration i (its own targets); min(i + 1, R) slots are valid."""
    R, B = 3, 2
    ring = (jnp.zeros((R, B, 4)), jnp.zeros((R, B, 6)), jnp.zeros((R, B, 3)), jnp.zeros((R, B, 3, 3)))
    add = jax.jit(replay_add)
    for i in range(5):
        data = tuple(jnp.full(a.shape[1:], float(i)) for a in ring)
        ring, flat, valid = add(ring, data, jnp.int32(i))
        slots = [[0, 0, 0], [0, 1, 0], [0, 1, 2], [3, 1, 2], [3, 4, 2]][i]
        np.testing.assert_array_equal(np.asarray(ring[0][:, 0, 0]), slots)
        assert flat[0].shape == (R * B, 4) and flat[3].shape == (R * B, 3, 3)
        np.testing.assert_array_equal(np.asarray(flat[2][:, 0]), np.repeat(slots, B))
        np.testing.assert_array_equal(np.asarray(valid), np.repeat(np.arange(R) < min(i + 1, R), B))


def test_s_step_trains_on_valid_rows_only():
    """Rows marked invalid (here NaN garbage) never enter a minibatch, the variance or the loss."""
    cond = ENV.default_condition()
    lg = init_local_controller(ENV, cond, T, init_var=1.0)
    lg = lg._replace(cov=lg.cov * 0.25, inv_cov=lg.inv_cov * 4.0)  # var 0.25: not the init value
    samples = ENV.rollout(lg_policy_fn, lg, jax.random.key(0), 4, cond)
    cfg = PolicyConfig(hidden=(16,))
    net = make_net(cfg, ENV.dU)
    params = init_policy(cfg, jax.random.key(1), ENV.dX, ENV.dU, init_var=3.0)
    params = fit_standardisation(params, samples.x.reshape(-1, ENV.dX), samples.ft.reshape(-1, 6))
    stack = lambda tree: jax.tree.map(lambda a: a[None], tree)  # noqa: E731
    data = s_step_data(stack(lg), stack(samples))  # B = 4 * 30 = 120 rows
    garbage = tuple(jnp.full((50,) + a.shape[1:], jnp.nan) for a in data)
    # valid rows interleaved with the garbage, as in a ring buffer that is not full yet
    padded = tuple(jnp.concatenate([g[:20], d, g[20:]]) for d, g in zip(data, garbage))
    valid = jnp.concatenate([jnp.zeros(20, bool), jnp.ones(120, bool), jnp.zeros(30, bool)])
    opt = optax.adam(1e-3)
    fit = jax.jit(lambda p, o, d, v, k: s_step(net, opt, p, o, d, k, 300, 25, 1e-4, v))
    new, _, loss = fit(params, opt.init(params.net), padded, valid, jax.random.key(2))
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(new.net))
    np.testing.assert_allclose(np.asarray(new.var), 0.25, rtol=1e-5)
    mu = policy_mean(net, new, data[0], data[1])
    np.testing.assert_allclose(float(loss), _kl_loss_f64(mu, data[2], data[3], None, _decay_f64(new, 1e-4)), rtol=1e-4)
    # it learned: the loss fell well below the untrained network's
    assert float(loss) < 0.5 * _kl_loss_f64(policy_mean(net, params, data[0], data[1]), data[2], data[3])


def _indefinite_problem(T=6, dX=3, dU=2, neg=-5.0):
    """A problem whose Quu is indefinite at small eta: the cost is concave in u."""
    rng = np.random.default_rng(0)
    Fm = np.tile(np.hstack([np.eye(dX), 0.1 * rng.normal(size=(dX, dU))]), (T, 1, 1))
    dyn = LinearGaussianDynamics(jnp.asarray(Fm, jnp.float32), jnp.zeros((T, dX)), jnp.tile(1e-3 * jnp.eye(dX), (T, 1, 1)),
                                 jnp.ones(dX), 0.01 * jnp.eye(dX))
    Cm = np.zeros((T, dX + dU, dX + dU))
    Cm[:, :dX, :dX] = np.eye(dX)
    Cm[:, dX:, dX:] = neg * np.eye(dU)
    cost = QuadraticCost(jnp.asarray(Cm, jnp.float32), jnp.zeros((T, dX + dU)))
    ref = ilqg.make_policy(jnp.zeros((T, dU, dX)), jnp.zeros((T, dU)), jnp.tile(jnp.eye(dU), (T, 1, 1)))
    return dyn, cost, ref


def test_c_step_non_pd_recovery():
    dyn, cost, ref = _indefinite_problem()
    step = jax.jit(c_step)
    # eta_init far too small: Quu = (Cuu + eta P) / eta is indefinite until eta > 5
    local, eta, info, ok = step(dyn, cost, ref, ref, jnp.float32(0.5), jnp.float32(1e-3))
    assert bool(ok) and bool(info.ok)
    assert float(eta) > 5.0
    assert np.linalg.eigvalsh(np.asarray(local.cov)).min() > 0
    assert np.all(np.isfinite(np.asarray(local.K)))
    # a broken problem (non-finite dynamics): the previous controller is kept, ok is False
    bad = dyn._replace(Fm=dyn.Fm.at[2, 0, 0].set(jnp.nan))
    prev = ref._replace(k=ref.k + 0.3)
    local, eta, info, ok = step(bad, cost, ref, prev, jnp.float32(0.5), jnp.float32(2.0))
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(local.k), np.asarray(prev.k))
    assert float(eta) == 2.0


def test_c_step_rejects_a_search_that_ends_outside_the_trust_region():
    dyn, cost, ref = _indefinite_problem(neg=1.0)  # a PD problem
    prev = ref._replace(k=ref.k + 0.3)
    # one round from a tiny eta: the search stops with KL far above the bound
    local, eta, info, ok = jax.jit(c_step, static_argnums=(6,))(dyn, cost, ref, prev, jnp.float32(1e-3), jnp.float32(1e-6), 1)
    assert float(info.kl) > 3 * 1e-3 and bool(info.ok)
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(local.k), np.asarray(prev.k))
    assert float(eta) == pytest.approx(1e-6)
    # the same search with enough rounds converges and is accepted
    local, eta, info, ok = jax.jit(c_step)(dyn, cost, ref, prev, jnp.float32(1e-3), jnp.float32(1e-6))
    assert bool(ok) and float(info.kl) <= 1.1e-3 * 1.0001


def test_select_reference_falls_back_on_a_bad_linearisation():
    dyn, cost, ref = _indefinite_problem(neg=1.0)
    prev = ref._replace(k=ref.k + 0.3)
    for ref_cost, prev_cost, expect in [(1.0, 1.0, False), (1.49, 1.0, False), (1.51, 1.0, True),
                                        (np.nan, 1.0, True), (np.inf, 1.0, True), (-2.0, -1.0, False)]:
        chosen, c, fb = select_reference(ref, prev, jnp.float32(ref_cost), jnp.float32(prev_cost), 1.5)
        assert bool(fb) == expect, (ref_cost, prev_cost)
        np.testing.assert_array_equal(np.asarray(chosen.k), np.asarray((prev if expect else ref).k))
        assert float(c) == pytest.approx(prev_cost if expect else ref_cost, nan_ok=True)


def test_config_validation():
    with pytest.raises(ValueError, match="algorithm"):
        MDGPSConfig(algorithm="badmm")
    with pytest.raises(ValueError, match="num_samples"):
        MDGPSConfig(num_samples=1)
    with pytest.raises(ValueError, match="step_mult"):
        MDGPSConstants(init_step_mult=5.0)
    with pytest.raises(ValueError, match="conditions"):
        make_train(MDGPSConfig(), ENV, conditions=jnp.zeros(3))
    with pytest.raises(ValueError, match="init_action_std"):
        MDGPSConstants(init_action_std=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="ref_fallback_ratio"):
        MDGPSConstants(ref_fallback_ratio=1.0)
    for bad in (1.0, 0.5, -2.0):
        with pytest.raises(ValueError, match="outlier_factor"):
            MDGPSConfig(outlier_factor=bad)


# ------------------------------------------------------------------ the train step


@pytest.fixture(scope="module")
def mdgps_run():
    """One MDGPS run on the linear system, shared by the tests below (one compile)."""
    cfg = MDGPSConfig(**BASE)
    init, step = make_train(cfg, ENV)
    state = init(jax.random.key(0))
    states, rows = [state], []
    for i in range(12):
        state, m = step(state, jax.random.key(100 + i))
        states.append(state)
        rows.append(jax.device_get(m))
    return cfg, init, step, states, rows


def test_train_step_compiles_once(mdgps_run):
    _, _, step, _, rows = mdgps_run
    assert step._cache_size() == 1
    assert [int(r["iteration"]) for r in rows[:3]] == [0, 1, 2]
    for r in rows:
        assert bool(r["cstep_ok"])
        assert 0 <= int(r["ref_fallback"]) <= 1
        for k in ("cost_mean", "kl", "eta", "step_mult", "policy_loss", "success_rate"):
            assert np.isfinite(r[k]), k
        assert r["cost_samples"].shape == (4,)
        assert r["success_samples"].shape == (4,) and set(np.unique(r["success_samples"])) <= {0.0, 1.0}
        assert float(np.mean(r["success_samples"])) == pytest.approx(float(r["success_rate"]))
        assert "final_tip_samples" not in r  # the linear system has no rollout_info


def test_train_step_traces_at_full_matmul_precision(mdgps_run):
    """Every matrix product of the train step lowers with HIGHEST precision (no TF32 on an
    NVIDIA GPU); JAX's default lowers them as DEFAULT."""
    from _hlo import dot_precisions

    _, _, step, states, _ = mdgps_run
    precs = dot_precisions(step.lower(states[0], jax.random.key(1)).as_text())
    assert len(precs) > 10
    assert set(precs) == {("HIGHEST", "HIGHEST")}


def test_mdgps_reaches_lqr_optimum_and_network_matches(mdgps_run):
    cfg, _, _, states, rows = mdgps_run
    K_opt, k_opt, expected_cost = lqr_reference(ENV, QUAD_COST)
    opt = expected_cost(K_opt, k_opt)
    start = expected_cost(*[np.asarray(a[0], np.float64) for a in (states[0].local.K, states[0].local.k)])
    final = states[-1]
    lg_cost = expected_cost(np.asarray(final.local.K[0], np.float64), np.asarray(final.local.k[0], np.float64))
    assert start > 3 * opt
    assert lg_cost <= 1.05 * opt, (lg_cost, opt)
    # the network's mean actions match the final local controller's on the latter's rollouts
    cond = ENV.default_condition()
    lg = jax.tree.map(lambda a: a[0], final.local)
    # jitted, not dispatched op by op (which compiles each rollout's scan body and every network op apart)
    s = jax.jit(lambda p: ENV.rollout(lg_policy_fn, p, jax.random.key(7), 16, cond, noise_scale=0.0))(lg)
    net = make_net(cfg.policy, ENV.dU)
    u_net = jax.jit(lambda p, x, ft: policy_mean(net, p, x, ft))(final.policy, s.x, s.ft)
    scale = float(jnp.sqrt(jnp.mean(s.u**2)))
    rms = float(jnp.sqrt(jnp.mean((u_net - s.u) ** 2)))
    print(f"network vs local controller: rms {rms:.3f}, action rms {scale:.3f}")
    # 0.21-0.27 of the action scale across CPU linalg lowerings (HLO / LAPACK) and safeguard settings: the
    # C-step accepts any eta within its 10% KL tolerance, and rounding changes which one from iteration 1 on
    assert rms < 0.35 * scale
    # and the network alone (mean action) is near-optimal too
    sc = make_step_cost(QUAD_COST, ENV.target_x, ENV.point_index, T)

    @jax.jit
    def nn_mean_cost(p):
        s_nn = ENV.rollout(network_policy_fn(cfg, ENV), p, jax.random.key(8), 64, cond, noise_scale=0.0)
        return jnp.mean(jnp.sum(trajectory_costs(sc, s_nn.x, s_nn.u), -1))

    nn_cost = float(nn_mean_cost(final.policy))
    print(f"LQR optimum {opt:.4f}, local controller {lg_cost:.4f}, network {nn_cost:.4f}")
    assert nn_cost <= 1.10 * opt, (nn_cost, opt)


def test_vmap_over_seeds_matches_single_runs(mdgps_run):
    _, init, step, states, rows = mdgps_run
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])
    vstep = jax.jit(jax.vmap(step))
    batch = jax.vmap(init)(keys)
    for i in range(3):
        batch, m = vstep(batch, jnp.stack([jax.random.key(100 + i), jax.random.key(200 + i)]))
        if i == 0:
            # seed 0 of the batch is the single run with the same keys, up to float32 rounding
            # (later iterations amplify rounding differences through the eta search and SGD)
            np.testing.assert_allclose(np.asarray(batch.local.k[0]), np.asarray(states[1].local.k), rtol=1e-2, atol=1e-2)
            np.testing.assert_allclose(float(m["cost_mean"][0]), float(rows[0]["cost_mean"]), rtol=1e-5)
    assert vstep._cache_size() == 1
    assert not np.allclose(np.asarray(batch.local.k[0]), np.asarray(batch.local.k[1]))
    assert m["cost_mean"].shape == (2,) and m["cost_samples"].shape == (2, 4)
    assert np.asarray(batch.iteration).tolist() == [3, 3]


class _EnvWithInfo(LinearPointMass):
    """The linear system plus a ``rollout_info`` like the MuJoCo envs' (tip = final point 0 minus target)."""

    def rollout_info(self, policy_fn, params, key, num_samples, cond, noise_scale=1.0):
        from vicjax.sim.env import RolloutInfo

        s = self.rollout(policy_fn, params, key, num_samples, cond, noise_scale)
        idx = np.arange(self.dX)[self.point_index][:3]
        tip = s.x[:, :, idx] - jnp.asarray(self.target_x, s.x.dtype)[idx]
        tip = jnp.concatenate([tip, tip[:, -1:]], axis=1)  # [N, T+1, 3]
        tilt = jnp.linalg.norm(tip, axis=-1) * 100.0
        return s, RolloutInfo(tip_local=tip, tilt_deg=tilt, min_dist=jnp.zeros(s.x.shape[:2]),
                              final_qpos=jnp.zeros((num_samples, 7)))


def test_per_sample_metrics_follow_rollout_info():
    """``success_samples`` and, for envs with ``rollout_info``, each sample's final tip and tilt,
    condition-major ``[M*N]`` like ``cost_samples``; the samples are those of ``rollout``."""
    env = _EnvWithInfo(T=T, x0_std=0.05)
    cfg = MDGPSConfig(algorithm="traj_opt", **BASE)
    conds = jnp.array([[0.3, -0.2, 0.25], [-0.25, 0.3, 0.1]], jnp.float32)
    init, step = make_train(cfg, env, conditions=conds)
    state = init(jax.random.key(0))
    _, m = step(state, jax.random.key(3))
    N = cfg.num_samples
    assert m["final_tip_samples"].shape == (2 * N, 3) and m["final_tilt_samples"].shape == (2 * N,)
    # recompute condition 1's rollouts as the train step drew them
    k_roll = jax.random.split(jax.random.key(3))[0]
    lg1 = jax.tree.map(lambda a: a[1], state.local)
    s1, info1 = env.rollout_info(lg_policy_fn, lg1, jax.random.split(k_roll, 2)[1], N, conds[1])
    np.testing.assert_allclose(np.asarray(m["final_tip_samples"][N:]), np.asarray(info1.tip_local[:, -1]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m["final_tilt_samples"][N:]), np.asarray(info1.tilt_deg[:, -1]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(m["success_samples"][N:]), np.asarray(s1.success, np.float32))
    # and the sample costs are those of these rollouts
    sc = make_step_cost(cfg.cost, env.target_x, env.point_index, env.T)
    np.testing.assert_allclose(np.asarray(m["cost_samples"][N:]), np.asarray(trajectory_costs(sc, s1.x, s1.u)).sum(-1),
                               rtol=1e-5)


class _PushedEnv(LinearPointMass):
    """The linear system whose initial controller pushes with a constant force ``U0`` (a preload)."""

    def init_controller(self, cond):
        K, _ = super().init_controller(cond)
        return K, jnp.asarray(U0, K.dtype)


U0 = (0.5, -0.3, 1.0)


def test_train_step_measures_the_action_penalty_from_the_preload():
    """``CostConfig.action_ref = "init"``: the train step's sample costs are the step cost with
    ``u_ref = u0`` of the initial controller, on the same rollouts (not the ``|u|^2`` costs)."""
    env = _PushedEnv(T=10, x0_std=0.05)
    cfg = MDGPSConfig(algorithm="traj_opt", **{**BASE, "cost": dataclasses.replace(QUAD_COST, action_ref="init")})
    conds = jnp.array([[0.3, -0.2, 0.25], [-0.25, 0.3, 0.1]], jnp.float32)
    init, step = make_train(cfg, env, conditions=conds)
    state = init(jax.random.key(0))
    _, m = step(state, jax.random.key(3))
    N = cfg.num_samples
    k_roll = jax.random.split(jax.random.key(3))[0]
    for c in range(2):
        lg = jax.tree.map(lambda a: a[c], state.local)
        s = env.rollout(lg_policy_fn, lg, jax.random.split(k_roll, 2)[c], N, conds[c])
        with_ref = trajectory_costs(make_step_cost(cfg.cost, env.target_x, env.point_index, env.T, np.asarray(U0)), s.x, s.u)
        from_zero = trajectory_costs(make_step_cost(cfg.cost, env.target_x, env.point_index, env.T), s.x, s.u)
        got = np.asarray(m["cost_samples"][c * N:(c + 1) * N])
        np.testing.assert_allclose(got, np.asarray(with_ref).sum(-1), rtol=1e-5)
        assert np.abs(got - np.asarray(from_zero).sum(-1)).min() > 1e-4  # the reference matters here


def test_traj_opt_variant_with_two_conditions_reaches_lqr_optimum():
    """iLQG alone (no network), through the same train step, two initial conditions at once (vmap).
    (On the linear system with ``rollout_info``: the program of the per-sample metrics test, one
    compile for both.)"""
    cfg = MDGPSConfig(algorithm="traj_opt", **BASE)
    conds = jnp.array([[0.3, -0.2, 0.25], [-0.25, 0.3, 0.1]], jnp.float32)
    init, step = make_train(cfg, _EnvWithInfo(T=T, x0_std=0.05), conditions=conds)
    state = init(jax.random.key(0))
    for i in range(6):
        state, m = step(state, jax.random.key(i))
    assert state.policy is None and np.isnan(float(m["policy_loss"]))
    assert m["kl_cond"].shape == (2,) and m["cost_samples"].shape == (8,)
    for c in range(2):
        K_opt, k_opt, expected_cost = lqr_reference(ENV, QUAD_COST, conds[c])
        opt = expected_cost(K_opt, k_opt)
        lg_cost = expected_cost(np.asarray(state.local.K[c], np.float64), np.asarray(state.local.k[c], np.float64))
        assert lg_cost <= 1.03 * opt, (c, lg_cost, opt)


# ------------------------------------------------------------------ runaway samples left out


def test_outlier_mask():
    m = lambda c, f=10.0: np.asarray(outlier_mask(jnp.asarray(c, jnp.float32), f)).tolist()  # noqa: E731
    assert m([0.3, 0.35, 0.4, 1100.0]) == [True, True, True, False]  # a runaway: 3000x the median
    assert m([0.3, 0.35, 0.4, 1.5]) == [True, True, True, True]  # an ordinary failure: 4x
    assert m([0.3, np.nan, 0.4, np.inf]) == [True, False, True, False]  # non-finite: out
    assert m([0.3, 0.35, 900.0, 1100.0]) == [True, True, True, True]  # half ran away: the median is no reference
    assert m([0.3, np.nan, np.nan, np.inf]) == [True, True, True, True]  # < 2 left: keep all (the fit needs 2)
    assert m([1.0, 1.2, 2.0, 3.0], 1.5) == [True, True, True, False]


def _run_steps(cfg, n, conds=None):
    init, step = make_train(cfg, ENV, conditions=conds)
    state = init(jax.random.key(0))
    rows = []
    for i in range(n):
        state, m = step(state, jax.random.key(100 + i))
        rows.append(jax.device_get(m))
    return state, rows, step


def _leaves(tree):
    """Every leaf of ``tree`` as a NumPy array (PRNG keys as their key data, as checkpoints store them)."""
    from vicjax.rundir import _to_storable

    return [np.asarray(leaf) for leaf in jax.tree.leaves(_to_storable(tree))]


def test_outlier_rejection_that_rejects_nothing_changes_nothing(mdgps_run):
    """MDGPS (``mdgps_run``'s train step and its state after 2 iterations): with a factor no
    sample exceeds, two train steps from the same state give exactly (bit for bit) the state
    and metrics of outlier_factor = 0, whose path is the same weighted code with every sample
    kept (on the MJX tasks the two programs' physics rounds apart anyway: see
    ``MDGPSConfig.outlier_factor``). Every weighted piece (cost expansion, buffer, prior,
    dynamics fit, policy linearisation, S-step) is on this path; ``traj_opt`` uses a subset of
    them (no linearisation, no S-step), so it is not compiled a second time here. Rejections,
    with the S-step replay of the MJX jobs, are in the next test."""
    base, _, step0, states, _ = mdgps_run
    _, step1 = make_train(dataclasses.replace(base, outlier_factor=1e6), ENV)
    a = b = states[2]
    for i in range(2):
        (a, ma), (b, mb) = step0(a, jax.random.key(7 + i)), step1(b, jax.random.key(7 + i))
        assert float(ma["rejected"]) == 0.0 and float(mb["rejected"]) == 0.0
        assert sorted(ma) == sorted(mb)
        for k in ma:
            np.testing.assert_array_equal(np.asarray(mb[k]), np.asarray(ma[k]), err_msg=k)
    for x, y in zip(_leaves(b), _leaves(a), strict=True):
        np.testing.assert_array_equal(x, y)


def test_outlier_rejection_in_the_train_step():
    """A factor just above 1 leaves out every sample costing > 1.01x its iteration's median: the
    train step still learns (finite, cost down, the network fitted on the kept rows), the buffer
    holds only kept rollouts, and the metric counts what was left out."""
    cfg = MDGPSConfig(**{**BASE, "sgd_steps": 300, "sstep_replay": 2, "outlier_factor": 1.01})
    state, rows, _ = _run_steps(cfg, 5)
    rejected = [int(r["rejected"]) for r in rows]
    assert all(0 <= n <= 2 for n in rejected) and sum(rejected) >= 4, rejected
    assert int(state.buffer.count[0]) == min(5 * 4 - sum(rejected), cfg.buffer_size)
    for r in rows:
        assert bool(r["cstep_ok"]) and np.isfinite(r["policy_loss"]) and np.isfinite(r["cost_mean"])
        costs = np.asarray(r["cost_samples"])
        assert int(np.sum(costs > 1.01 * np.median(costs))) == int(r["rejected"])
    assert rows[-1]["cost_mean"] < 0.5 * rows[0]["cost_mean"], [float(r["cost_mean"]) for r in rows]
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(state.policy))
