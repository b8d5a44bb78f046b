"""Per-iteration cost of XLA while loops on this device (a probe for XLA_FLAGS choices).

A lax.scan of ``steps`` steps whose body runs a data-dependent while_loop of ``inner``
trips (like MJX's Newton solver) around a small matmul, at batch 4. Prints one JSON line:
the time per scan step for each trip count (the cost of a trip is the difference between
rows). Run it under different ``XLA_FLAGS`` to compare,
e.g. ``--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL``.
"""
import argparse
import json
import os
import time

import jax
import jax.numpy as jnp


def make(steps: int, inner: int, n: int = 64):
    def body(x, _):
        def cond(c):
            i, y = c
            return (i < inner) & (jnp.abs(y).max() < 1e6)

        def step(c):
            i, y = c
            return i + 1, jnp.tanh(y @ y.T @ y * 1e-3 + y)

        _, x = jax.lax.while_loop(cond, step, (jnp.int32(0), x))
        return x, x[0, 0]

    @jax.jit
    def run(x):
        return jax.lax.scan(body, x, None, length=steps)

    return run, jnp.ones((4, n), jnp.float32) * 0.1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2500, help="scan steps (default 2500: one rollout's physics steps)")
    ap.add_argument("--inner", type=int, nargs="+", default=[0, 1, 6],
                    help="while-loop trip counts, one row each (default 0 1 6; MJX's Newton cap is 6)")
    args = ap.parse_args()
    out = {"device": jax.devices()[0].device_kind, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": []}
    for inner in args.inner:
        run, x = make(args.steps, inner)
        t0 = time.perf_counter()
        jax.block_until_ready(run(x))
        comp = time.perf_counter() - t0
        best = 1e9
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run(x))
            best = min(best, time.perf_counter() - t0)
        out["rows"].append({"inner": inner, "compile_s": comp, "seconds": best, "us_per_step": best / args.steps * 1e6})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
