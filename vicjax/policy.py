"""The force-aware neural-network policy of the paper (Flax linen), and its KL loss.

Architecture (Luo et al. 2019, Sec. IV-D, Fig. "Neural Network Architecture"): the
robot state ``x`` goes through an MLP; the low-pass-filtered force/torque reading ``f``
(the environments' ``Samples.ft`` is already filtered) is concatenated into the
second-last layer, i.e. it joins the input of the last hidden layer::

    h_1 = relu(W_1 xs + b_1), ..., h_L = relu(W_L [h_{L-1}; fs] + b_L),  mu = W_o h_L + b_o

with ``xs``, ``fs`` the standardised inputs. ``ft_input="first"`` is the ablation of the
paper's Table II (``h_1 = relu(W_1 [xs; fs] + b_1)``), ``"none"`` ignores the F/T reading.

The head is Gaussian, ``pi(u | x, f) = N(mu(x, f), diag(var))``, with ``var`` set as MDGPS
sets it (not learned by gradient): ``var_j = 1 / mean_b(P_b,jj)`` over the S-step's
training targets (``vicjax.mdgps``). Observation standardisation (``mean``, ``1/max(std,
1e-3)``) is fitted once, on the first S-step's data, as the reference does, and stored in
``PolicyParams`` with the weights.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

FtInput = Literal["second_last", "first", "none"]
FT_INPUTS = ("second_last", "first", "none")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """The network policy's architecture and S-step loss settings.

    Attributes:
      hidden: hidden layer widths (at least one layer).
      ft_input: where the F/T reading enters: ``second_last`` (the paper's), ``first``
        (Table II ablation) or ``none``.
      weight_decay: L2 penalty ``1/2 wd sum(W^2)`` on the kernels in the S-step loss.
      goal_relative: the network sees the state relative to its condition's goal state,
        ``x - x*(cond)`` (joint angles minus the goal's IK angles, tool points minus their
        targets), instead of ``x``; not in the paper's text, but its GPS framework measures the
        end-effector points from their targets ("so that the goal is always zero"). With one
        training condition it trains the same network (the standardisation absorbs the
        constant shift); it matters where the goal moves: several training conditions, and a
        controller told of a moved goal (``vicjax.mdgps.GoalRelative``).
    """

    hidden: tuple[int, ...] = (64, 64)
    ft_input: FtInput = "second_last"
    weight_decay: float = 1e-4
    goal_relative: bool = False

    def __post_init__(self):
        if len(self.hidden) < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"PolicyConfig.hidden needs >= 1 positive widths, got {self.hidden}")
        if self.ft_input not in FT_INPUTS:
            raise ValueError(f"PolicyConfig.ft_input must be one of {FT_INPUTS}, got {self.ft_input!r}")
        if self.weight_decay < 0:
            raise ValueError(f"PolicyConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if not isinstance(self.goal_relative, bool):
            raise ValueError(f"PolicyConfig.goal_relative must be True or False, got {self.goal_relative!r}")


class PolicyNet(nn.Module):
    """Mean network ``mu(xs [..., dX], fs [..., 6]) -> [..., dU]`` on standardised inputs."""

    hidden: tuple[int, ...]
    dU: int
    ft_input: FtInput = "second_last"

    @nn.compact
    def __call__(self, xs, fs):
        h = jnp.concatenate([xs, fs], -1) if self.ft_input == "first" else xs
        n = len(self.hidden)
        for i, width in enumerate(self.hidden):
            if self.ft_input == "second_last" and i == n - 1:
                h = jnp.concatenate([h, fs], -1)
            h = nn.relu(nn.Dense(width, name=f"hidden_{i}")(h))
        return nn.Dense(self.dU, name="out")(h)


class PolicyParams(NamedTuple):
    """Everything the network policy needs at run time (a pytree).

    Attributes:
      net: Flax variables of ``PolicyNet``.
      x_mean: ``[dX]`` state mean of the standardisation.
      x_scale: ``[dX]`` ``1 / max(std, 1e-3)`` of the state.
      ft_mean: ``[6]`` F/T mean.
      ft_scale: ``[6]`` F/T scale.
      var: ``[dU]`` diagonal action variance of the Gaussian head.
    """

    net: Any
    x_mean: jax.Array
    x_scale: jax.Array
    ft_mean: jax.Array
    ft_scale: jax.Array
    var: jax.Array


def make_net(config: PolicyConfig, dU: int) -> PolicyNet:
    """The Flax module for ``config`` and action size ``dU``."""
    return PolicyNet(hidden=tuple(config.hidden), dU=dU, ft_input=config.ft_input)


def init_policy(config: PolicyConfig, key: jax.Array, dX: int, dU: int, init_var=1.0) -> PolicyParams:
    """Fresh parameters: Flax default initialisation, identity standardisation, var ``init_var`` (scalar or ``[dU]``)."""
    net = make_net(config, dU)
    variables = net.init(key, jnp.zeros((dX,)), jnp.zeros((6,)))
    return PolicyParams(
        net=variables,
        x_mean=jnp.zeros((dX,)),
        x_scale=jnp.ones((dX,)),
        ft_mean=jnp.zeros((6,)),
        ft_scale=jnp.ones((6,)),
        var=jnp.full((dU,), init_var),
    )


def fit_standardisation(params: PolicyParams, x, ft, min_std: float = 1e-3) -> PolicyParams:
    """Fit the input standardisation to data ``x [B, dX]``, ``ft [B, 6]`` (reference: once, at the first S-step)."""
    return params._replace(
        x_mean=jnp.mean(x, 0),
        x_scale=1.0 / jnp.maximum(jnp.std(x, 0), min_std),
        ft_mean=jnp.mean(ft, 0),
        ft_scale=1.0 / jnp.maximum(jnp.std(ft, 0), min_std),
    )


def policy_mean(net: PolicyNet, params: PolicyParams, x, ft):
    """Network mean action ``[..., dU]`` for raw ``x [..., dX]``, ``ft [..., 6]``."""
    xs = (x - params.x_mean) * params.x_scale
    fs = (ft - params.ft_mean) * params.ft_scale
    return net.apply(params.net, xs, fs)


def make_policy_fn(config: PolicyConfig, dU: int):
    """The environment-contract policy function of the network.

    Returns:
      ``policy_fn(params: PolicyParams, x_t [dX], ft_t [6], t, eps_t [dU]) -> u_t [dU]``
      ``= mu(x_t, ft_t) + sqrt(var) * eps_t`` (``eps = 0`` gives the mean action).
    """
    net = make_net(config, dU)

    def policy_fn(params, x_t, ft_t, t, eps_t):
        del t
        return policy_mean(net, params, x_t, ft_t) + jnp.sqrt(params.var) * eps_t

    return policy_fn


def kl_loss(net: PolicyNet, params: PolicyParams, x, ft, u_target, prec, weight_decay: float = 0.0, weights=None):
    """The S-step loss: precision-weighted squared error plus weight decay.

    ``loss = sum_b (u_b - mu(o_b))' P_b (u_b - mu(o_b)) / (2B) + 1/2 wd sum_kernels W^2``,
    which is, up to terms constant in the mean, ``KL(pi_theta || p_local)`` averaged over
    the batch (Montgomery & Levine 2016).

    Args:
      net: the Flax module.
      params: policy parameters (only ``net`` is differentiated by callers).
      x: ``[B, dX]`` states; ft: ``[B, 6]`` F/T readings.
      u_target: ``[B, dU]`` local-controller mean actions ``K_t x_b + k_t``.
      prec: ``[B, dU, dU]`` weighted local precisions.
      weight_decay: the L2 weight.
      weights: optional ``[B]`` non-negative row weights: the fit term becomes
        ``sum_b w_b r_b' P_b r_b / (2 sum_b w_b)`` (``None``: all 1).

    Returns:
      scalar loss.
    """
    mu = policy_mean(net, params, x, ft)
    r = u_target - mu
    q = jnp.einsum("bi,bij,bj->b", r, prec, r)
    if weights is None:
        fit = 0.5 * jnp.mean(q)
    else:  # rows of weight 0 are ignored, whatever they hold
        fit = 0.5 * jnp.sum(jnp.where(weights > 0, weights * q, 0.0)) / jnp.sum(weights)
    kernels = [leaf for path, leaf in jax.tree_util.tree_flatten_with_path(params.net)[0] if "kernel" in jax.tree_util.keystr(path)]
    decay = 0.5 * weight_decay * sum(jnp.sum(w * w) for w in kernels)
    return fit + decay


__all__ = [
    "FT_INPUTS",
    "PolicyConfig",
    "PolicyNet",
    "PolicyParams",
    "fit_standardisation",
    "init_policy",
    "kl_loss",
    "make_net",
    "make_policy_fn",
    "policy_mean",
]
