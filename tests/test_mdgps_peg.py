"""MDGPS on the MJX ``peg`` task with the paper's settings (4 rollouts per iteration, T = 100
at 20 Hz, at most 10 iterations): training from the default start reaches a successful
insertion. Slow on a CPU (compile 3-10 min and 20-70 s per iteration on the shared 2-core
machine): marked slow. Measured with this configuration and these keys (as a script, 2026-12-12):
sample costs 2.34, 2.03, 1.81, 1.56, 1.69, 1.21 with 1 of 4 samples inserted at iteration 5.
Twice under pytest the process stalled in XLA:CPU (every thread asleep in the first
iteration's ``block_until_ready``), a runtime deadlock also seen outside pytest, since fixed
(``vicjax._lapack``). Session 2 (2026-12-12): 12 iterations of the same job on the CPU
lowered the cost 2.34 -> 1.48 with no successful sample; this test is not passing yet (see
benchmarks/README.md, "Train step", for why)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from vicjax.mdgps import MDGPSConfig, make_train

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
        if rates[-1] > 0:
            break
    print("success rates", rates, "costs", np.round(costs, 3))
    assert max(rates) > 0, (rates, costs)
    assert costs[-1] < costs[0]
