"""vicjax.policy: architecture (where F/T enters), standardisation, the KL loss, the contract policy_fn."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax.policy import PolicyConfig, fit_standardisation, init_policy, kl_loss, make_net, make_policy_fn, policy_mean

dX, dU = 7, 3


def _dense_shapes(params):
    return {name: tuple(layer["kernel"].shape) for name, layer in params.net["params"].items()}


def test_ft_enters_second_last_layer_or_first():
    p = init_policy(PolicyConfig(hidden=(16, 8)), jax.random.key(0), dX, dU)
    assert _dense_shapes(p) == {"hidden_0": (dX, 16), "hidden_1": (16 + 6, 8), "out": (8, dU)}
    p = init_policy(PolicyConfig(hidden=(16, 8), ft_input="first"), jax.random.key(0), dX, dU)
    assert _dense_shapes(p) == {"hidden_0": (dX + 6, 16), "hidden_1": (16, 8), "out": (8, dU)}
    p = init_policy(PolicyConfig(hidden=(16, 8), ft_input="none"), jax.random.key(0), dX, dU)
    assert _dense_shapes(p) == {"hidden_0": (dX, 16), "hidden_1": (16, 8), "out": (8, dU)}


def test_forward_matches_numpy_mlp(x64):
    """The second-last-layer architecture written out by hand in float64."""
    cfg = PolicyConfig(hidden=(5, 4))
    p = init_policy(cfg, jax.random.key(1), dX, dU)
    rng = np.random.default_rng(0)
    x, ft = rng.normal(size=(10, dX)), rng.normal(size=(10, 6))
    p = fit_standardisation(p, jnp.asarray(rng.normal(size=(50, dX)) * 3 + 1), jnp.asarray(rng.normal(size=(50, 6)) * 0.01))
    w = {k: {kk: np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in p.net["params"].items()}
    xs = (x - np.asarray(p.x_mean)) * np.asarray(p.x_scale)
    fs = (ft - np.asarray(p.ft_mean)) * np.asarray(p.ft_scale)
    h = np.maximum(xs @ w["hidden_0"]["kernel"] + w["hidden_0"]["bias"], 0)
    h = np.maximum(np.concatenate([h, fs], -1) @ w["hidden_1"]["kernel"] + w["hidden_1"]["bias"], 0)
    mu = h @ w["out"]["kernel"] + w["out"]["bias"]
    got = policy_mean(make_net(cfg, dU), p, jnp.asarray(x), jnp.asarray(ft))
    np.testing.assert_allclose(np.asarray(got), mu, rtol=1e-12, atol=1e-12)


def test_standardisation_is_fitted_and_floored():
    p = init_policy(PolicyConfig(), jax.random.key(0), dX, dU)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, dX)) * np.arange(1, dX + 1) + 5.0
    x[:, 0] = 2.0  # constant column: std floored at 1e-3
    ft = np.zeros((200, 6))
    q = fit_standardisation(p, jnp.asarray(x), jnp.asarray(ft))
    np.testing.assert_allclose(np.asarray(q.x_mean), x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(q.x_scale)[1:], 1 / x.std(0)[1:], rtol=1e-4)
    assert float(q.x_scale[0]) == pytest.approx(1e3)
    np.testing.assert_allclose(np.asarray(q.ft_scale), 1e3)


def test_policy_fn_contract_and_loss(x64):
    cfg = PolicyConfig(hidden=(8,))
    p = init_policy(cfg, jax.random.key(2), dX, dU, init_var=0.25)
    fn = make_policy_fn(cfg, dU)
    x, ft = jnp.ones(dX), jnp.zeros(6)
    mean = fn(p, x, ft, jnp.int32(3), jnp.zeros(dU))
    eps = jnp.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(fn(p, x, ft, 3, eps) - mean), 0.5 * np.asarray(eps), rtol=1e-12)
    # kl_loss: precision-weighted squared error / (2B) + 1/2 wd |W|^2
    rng = np.random.default_rng(3)
    X, F, U = rng.normal(size=(6, dX)), rng.normal(size=(6, 6)), rng.normal(size=(6, dU))
    L = rng.normal(size=(6, dU, dU))
    P = L @ np.swapaxes(L, -1, -2) + np.eye(dU)
    mu = np.asarray(policy_mean(make_net(cfg, dU), p, jnp.asarray(X), jnp.asarray(F)))
    r = U - mu
    wsq = sum(float(np.sum(np.asarray(v["kernel"]) ** 2)) for v in p.net["params"].values())
    ref = np.mean(np.einsum("bi,bij,bj->b", r, P, r)) / 2 + 0.5 * 0.1 * wsq
    got = kl_loss(make_net(cfg, dU), p, jnp.asarray(X), jnp.asarray(F), jnp.asarray(U), jnp.asarray(P), 0.1)
    assert float(got) == pytest.approx(ref, rel=1e-6)  # Flax keeps float32 kernels: the decay sum is float32


def test_bad_config():
    with pytest.raises(ValueError, match="ft_input"):
        PolicyConfig(ft_input="last")
    with pytest.raises(ValueError, match="hidden"):
        PolicyConfig(hidden=())
