"""MDGPS on the MJX ``peg`` task with the paper's settings (4 rollouts per iteration, T = 100
at 20 Hz, 10 iterations): training from the default start inserts the peg, and the trained
local controllers insert it with their mean action in most randomised trials. Slow on a CPU
(compile ~70 s, 5-13 s per iteration on the 2-core machine): marked slow.

Measured (0.25 mm edge break, the peg's task-space loop ``TaskSpec.loop_task_kp``,
``MJXEnv.action_std``): sample success 0.25-0.75 per iteration; the default job's final
local controllers insert 38 of 50 evaluation trials (mean action), the network 21 of 50.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from vicjax.mdgps import MDGPSConfig, lg_policy_fn, make_train

pytestmark = pytest.mark.slow


def test_peg_mdgps_reaches_insertion_within_10_iterations():
    from vicjax.sim import make_env

    env = make_env("peg")
    assert (env.T, env.dt_control, env.dU) == (100, 0.05, 6)
    cfg = MDGPSConfig()  # paper/reference defaults: 4 rollouts, MDGPS with the force-aware network
    init, step = make_train(cfg, env)
    state = init(jax.random.key(0))
    rates, costs = [], []
    for i in range(10):
        state, m = step(state, jax.random.fold_in(jax.random.key(0), i))
        rates.append(float(m["success_rate"]))
        costs.append(float(m["cost_mean"]))
        assert np.isfinite(costs[-1]) and costs[-1] < 10 * costs[0], costs  # no blow-up (the safeguards of vicjax.mdgps)
    print("success rates", rates, "costs", np.round(costs, 3))
    assert max(rates[1:]) > 0, (rates, costs)  # inserted after learning (iteration 0 is the initial controller)
    # the trained local controller, mean action, 16 randomised trials (38/50 measured on the default job)
    lg = jax.tree.map(lambda a: a[0], state.local)
    cond = jax.tree.map(lambda a: a[0], state.conditions)
    s = jax.jit(lambda k: env.rollout(lg_policy_fn, lg, k, 16, cond, noise_scale=0.0))(jax.random.key(7))
    rate = float(np.mean(np.asarray(s.success)))
    print("local controller, mean action:", rate)
    assert rate >= 0.5, rate
