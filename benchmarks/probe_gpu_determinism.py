"""Is one `peg` train step bit-reproducible on this machine?

Calls the compiled train step twice on the same state and key in one process and compares every
leaf of the new state and metrics, then the rollout alone twice. Run under different XLA_FLAGS
(e.g. --xla_gpu_deterministic_ops=true) to see which setting makes it reproducible.
    python benchmarks/probe_gpu_determinism.py [--save FILE.npz]
(--save writes the first call's state and metrics and the first rollout, to compare two processes;
--calls N times N - 1 calls after the compiling one, which all must match the first; --no-rollout
skips the rollout part. The JSON line is printed after the step part and again after the rollout part.
--chain N: instead, N chained training iterations from the initial state (keys 1..N), as a training run
makes them; the per-iteration mean sample cost is printed and --save writes every iteration's metrics and
the last state, to compare two processes over several iterations.)
"""
import argparse
import json
import os
import time

import vicjax  # noqa: F401  (XLA flags first)

import jax
import numpy as np

from vicjax.mdgps import MDGPSConfig, lg_policy_fn, make_train
from vicjax.sim import make_env


def leaves(tree):
    """The leaves of ``tree`` other than PRNG keys (which NumPy cannot hold)."""
    return [x for x in jax.tree.leaves(tree)
            if not jax.dtypes.issubdtype(getattr(x, "dtype", np.float64), jax.dtypes.prng_key)]


def _max_abs_diff(x, y):
    """Largest |x - y| over the positions where x and y differ (inf where one side is not finite)."""
    eq = (x == y) | (np.isnan(x) & np.isnan(y))
    with np.errstate(invalid="ignore"):  # inf - inf where both sides hold the same inf
        d = np.where(eq, 0.0, np.abs(x - y))
    return float(np.max(np.nan_to_num(d, nan=np.inf), initial=0.0))


def diff(a, b):
    la, lb = leaves(a), leaves(b)
    fl = [(np.asarray(x, np.float64), np.asarray(y, np.float64)) for x, y in zip(la, lb)
          if np.issubdtype(np.asarray(x).dtype, np.floating)]
    same = [np.array_equal(x, y, equal_nan=True) for x, y in fl]
    d = [0.0 if s_ else _max_abs_diff(x, y) for (x, y), s_ in zip(fl, same)]
    return {"leaves": len(d), "differing": sum(not s_ for s_ in same), "max_abs": max(d) if d else 0.0}


ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--save", help="write the first call's state and metrics (and the first rollout) to this .npz")
ap.add_argument("--calls", type=int, default=2, help="train-step calls on the same state (>= 2; the first compiles)")
ap.add_argument("--no-rollout", action="store_true", help="skip the rollout-alone comparison")
ap.add_argument("--chain", type=int, default=0, help="N chained iterations instead (see the docstring)")
ap.add_argument("--outlier-factor", type=float, default=0.0,
                help="MDGPSConfig.outlier_factor (0: off; with 10 the weighted means round differently from plain ones, "
                     "so the two programs part from iteration 0 on peg although nothing is rejected)")
args = ap.parse_args()
if args.calls < 2:
    ap.error("--calls must be >= 2 (the first call compiles)")

env = make_env("peg", T=100)
cfg = MDGPSConfig(outlier_factor=args.outlier_factor)
init, step = make_train(cfg, env)
state = init(jax.random.key(0))
if args.chain:
    s, saved = state, {}
    for it in range(args.chain):
        t = time.perf_counter()
        s, m = jax.block_until_ready(step(s, jax.random.key(1 + it)))
        print(json.dumps({"iteration": it, "s": round(time.perf_counter() - t, 3), "mean_cost": float(m["cost_mean"]),
                          "rejected": float(m["rejected"])}),
              flush=True)
        saved.update({f"m{it}_{i}": np.asarray(x) for i, x in enumerate(leaves(m))})
    saved.update({f"s_{i}": np.asarray(x) for i, x in enumerate(leaves(s))})
    if args.save:
        np.savez(args.save, **saved)
    raise SystemExit(0)
t0 = time.perf_counter()
s1, m1 = jax.block_until_ready(step(state, jax.random.key(1)))
t1 = time.perf_counter()
times = []
for _ in range(args.calls - 1):  # every later call must reproduce the first
    t = time.perf_counter()
    s2, m2 = jax.block_until_ready(step(state, jax.random.key(1)))
    times.append(time.perf_counter() - t)
out = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "device": jax.devices()[0].device_kind,
       "first_call_s": t1 - t0, "second_call_s": times[0], "later_calls_s": times, "best_call_s": min(times),
       "step_state": diff(s1, s2), "step_metrics": diff(m1, m2)}
print(json.dumps(out), flush=True)
if args.no_rollout:
    if args.save:
        np.savez(args.save, **{f"a{i}": np.asarray(x) for i, x in enumerate(leaves((s1, m1)))})
    raise SystemExit(0)
roll = jax.jit(lambda lg, k, c: jax.vmap(lambda l_, k_, c_: env.rollout(lg_policy_fn, l_, k_, cfg.num_samples, c_))(
    lg, jax.random.split(k, state.eta.shape[0]), c))
r1 = jax.block_until_ready(roll(state.local, jax.random.key(3), state.conditions))
r2 = jax.block_until_ready(roll(state.local, jax.random.key(3), state.conditions))
out["rollout"] = diff(r1, r2)
print(json.dumps(out), flush=True)
if args.save:
    np.savez(args.save, **{f"a{i}": np.asarray(x) for i, x in enumerate(leaves((s1, m1, r1)))})
