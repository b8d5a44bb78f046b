"""The figures of a run: training curves and the paper's ``policy_action`` and ``ftdata`` plots (matplotlib, Agg).

matplotlib is imported inside the plotting functions, so importing this module is cheap.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path) -> Path:
    """Lay out ``fig``, write it to ``path`` (PNG, 120 dpi), close it; returns the path."""
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_training(rows: Sequence[Mapping], path: str | os.PathLike) -> Path:
    """Cost (mean over the iteration's rollouts) and sample success rate per iteration, one PNG."""
    plt = _pyplot()
    it = [r["iteration"] for r in rows]
    cost = [np.nan if r.get("cost_mean") is None else r["cost_mean"] for r in rows]
    succ = [np.nan if r.get("success_rate") is None else r["success_rate"] for r in rows]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    a0.plot(it, cost, "o-")
    a0.set_ylabel("cost (mean of rollouts)")
    a0.grid(alpha=0.3)
    a1.plot(it, succ, "o-", color="C2")
    a1.set_ylim(-0.05, 1.05)
    a1.set_ylabel("success rate of rollouts")
    a1.set_xlabel("iteration")
    a1.grid(alpha=0.3)
    return _save(plt, fig, path)


def policy_action_stats(policy_fn: Callable, params, x: jax.Array, ft: jax.Array, dU: int) -> tuple[jax.Array, jax.Array]:
    """Mean and variance of a policy's action along one rollout.

    Under the environment contract ``u = policy_fn(params, x_t, ft_t, t, eps_t)`` is affine
    in ``eps_t`` (``mean + L eps``), so the mean is the action at ``eps = 0`` and the
    covariance is ``J J'`` with ``J = du/deps``.

    Args:
      policy_fn: the policy function of the environment contract.
      params: its parameters.
      x: ``[T, dX]`` states of the rollout.
      ft: ``[T, 6]`` F/T readings of the rollout.
      dU: action size.

    Returns:
      ``(mean [T, dU], var [T, dU])``.
    """
    T = x.shape[0]
    zero = jnp.zeros((dU,), x.dtype)

    def one(xt, ftt, t):
        f = lambda e: policy_fn(params, xt, ftt, t, e)  # noqa: E731
        J = jax.jacfwd(f)(zero)
        return f(zero), jnp.sum(J * J, axis=1)

    return jax.jit(jax.vmap(one))(x, ft, jnp.arange(T, dtype=jnp.int32))


def plot_policy_action(
    mean, var, dt: float, path: str | os.PathLike, labels: Sequence[str] | None = None, title: str | None = None
) -> Path:
    """The paper's figure "policy_action": each action dimension's mean over time, with +-1 std bars.

    Args:
      mean: ``[T, dU]`` action means of one successful rollout.
      var: ``[T, dU]`` action variances.
      dt: control period (s).
      path: PNG to write.
      labels: ``dU`` names (e.g. ``Fx [N]``).
    """
    plt = _pyplot()
    mean, var = np.asarray(mean), np.asarray(var)
    T, dU = mean.shape
    labels = list(labels) if labels is not None else [f"u{i}" for i in range(dU)]
    t = np.arange(T) * dt
    cols = 2 if dU > 3 else 1
    rows = math.ceil(dU / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 1.8 * rows + 0.6), sharex=True, squeeze=False)
    for j in range(rows * cols):
        ax = axes[j % rows, j // rows]
        if j >= dU:
            ax.axis("off")
            continue
        ax.errorbar(t, mean[:, j], yerr=np.sqrt(np.maximum(var[:, j], 0)), fmt="-", lw=1, elinewidth=0.6, capsize=0)
        ax.set_ylabel(labels[j])
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title or "policy action: mean and standard deviation")
    return _save(plt, fig, path)


def plot_ftdata(ft, dt: float, path: str | os.PathLike, title: str | None = None) -> Path:
    """The paper's figure "ftdata": the 6-axis force/torque trace of one insertion.

    Args:
      ft: ``[T, 6]`` readings ``[Fx, Fy, Fz, Tx, Ty, Tz]`` (N, N m).
      dt: control period (s).
      path: PNG to write.
    """
    plt = _pyplot()
    ft = np.asarray(ft)
    t = np.arange(ft.shape[0]) * dt
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(6, 4.5), sharex=True)
    for j, n in enumerate("xyz"):
        a0.plot(t, ft[:, j], label=f"F{n}")
        a1.plot(t, ft[:, 3 + j], label=f"T{n}")
    a0.set_ylabel("force [N]")
    a1.set_ylabel("torque [N m]")
    a1.set_xlabel("time [s]")
    for a in (a0, a1):
        a.legend(loc="upper right", ncol=3, fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle(title or "force/torque during insertion")
    return _save(plt, fig, path)


__all__ = ["plot_ftdata", "plot_policy_action", "plot_training", "policy_action_stats"]
