"""Strong and weak scaling over devices: rollouts and a grid of train steps (``vicjax.sharding``).

For each device count ``n`` in 1, 2, 4, 8 (those that ``jax.devices()`` has; the first
``n`` are used), one mesh ``vicjax.sharding.make_mesh(n)`` and:

- rollouts: ``shard_rollout`` of the local-controller policy, the sample axis split over
  the devices. Strong scaling: a fixed total batch (``--rollout-batch``); weak scaling: a
  fixed batch per device (``--rollout-per-device``), total ``n`` times it.
- train steps: the grid of a Table I-like run, seeds batched with ``jax.vmap`` and split
  over the devices (``shard_seeds``), one MDGPS iteration per call. Strong: a fixed number
  of seeds (``--train-seeds``); weak: ``--train-per-device`` seeds per device.

Parallel efficiency: strong ``t_1 / (n t_n)``, weak ``t_1 / t_n`` (1.0 is perfect).
Each configuration is compiled once (compile time reported), warmed up, then timed as the
best of ``--repeats`` calls with ``block_until_ready``.

On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` gives 8 host "devices"
that share the same cores: the figures then show the sharding overhead, not a speed-up.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/bench_scaling.py --quick --out /tmp/s.json
    python benchmarks/bench_scaling.py --out scaling_gpu.json            # on a multi-GPU machine

Device-agnostic. Defaults: on a GPU, peg rollouts (T = 100, 1024 total / 256 per device) and
the linear env's train step (T = 100, network policy; ``--train-task peg`` for the MJX task);
on a CPU, small sizes. ``--quick``: smallest sizes (a check that it runs).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # OpenBLAS threads deadlock under concurrent XLA LAPACK calls

import vicjax  # noqa: E402  (XLA flags before jax starts)

import jax  # noqa: E402

from vicjax import sharding as vs  # noqa: E402
from vicjax.mdgps import MDGPSConfig, init_local_controller, lg_policy_fn, make_train  # noqa: E402
from vicjax.policy import PolicyConfig  # noqa: E402


def make_task(name: str, T: int):
    if name == "linear":
        from vicjax.envs import LinearPointMass

        return LinearPointMass(T=T, x0_std=0.05)
    from vicjax.sim.env import make_env

    return make_env(task=name, T=T)


def _time(fn, args, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))  # compile + first run
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    best = min(times)
    return first, best


def bench_rollouts(env, counts, total: int, per_device: int, repeats: int) -> list[dict]:
    cond = env.default_condition()
    params = init_local_controller(env, cond, env.T, 1.0)
    rows, seen = [], {}
    for mode in ("strong", "weak"):
        for n in counts:
            N = total if mode == "strong" else per_device * n
            if (n, N) not in seen:  # strong and weak share a configuration at some n: time it once
                fn = vs.shard_rollout(env, lg_policy_fn, N, vs.make_mesh(n))
                seen[n, N] = _time(fn, (params, jax.random.key(1), cond), repeats)
            first, best = seen[n, N]
            rows.append(dict(bench="rollout", mode=mode, devices=n, batch=N, seconds=best,
                             rollouts_per_s=N / best, first_call_s=first))
    return _efficiency(rows)


def bench_train(env, counts, seeds_total: int, per_device: int, repeats: int, sgd_steps: int) -> list[dict]:
    cfg = MDGPSConfig(sgd_steps=sgd_steps, em_iters=10, buffer_size=8, policy=PolicyConfig(hidden=(64, 64)))
    init, step = make_train(cfg, env)
    rows, seen = [], {}
    for mode in ("strong", "weak"):
        for n in counts:
            S = seeds_total if mode == "strong" else per_device * n
            if (n, S) not in seen:
                s_init, s_step = vs.shard_seeds(init, step, vs.make_mesh(n))
                state = s_init(jax.random.split(jax.random.key(0), S))
                seen[n, S] = _time(lambda st, k: s_step(st, k)[1], (state, jax.random.split(jax.random.key(1), S)),
                                   repeats)
            first, best = seen[n, S]
            rows.append(dict(bench="train_step", mode=mode, devices=n, batch=S, seconds=best,
                             steps_per_s=S / best, first_call_s=first))
    return _efficiency(rows)


def _efficiency(rows):
    for mode in ("strong", "weak"):
        sel = [r for r in rows if r["mode"] == mode]
        base = next((r for r in sel if r["devices"] == 1), None)
        for r in sel:
            if base is None:
                r["efficiency"] = None
            elif mode == "strong":
                r["efficiency"] = base["seconds"] / (r["devices"] * r["seconds"])
            else:
                r["efficiency"] = base["seconds"] / r["seconds"]
    return rows


def table(rows) -> str:
    out = ["| bench | mode | devices | batch | time / call | throughput | efficiency | first call (compile) |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        thr = r.get("rollouts_per_s", r.get("steps_per_s"))
        unit = "rollouts/s" if r["bench"] == "rollout" else "seed-steps/s"
        eff = "-" if r["efficiency"] is None else f"{r['efficiency']:.2f}"
        out.append(f"| {r['bench']} | {r['mode']} | {r['devices']} | {r['batch']} | {r['seconds'] * 1e3:.1f} ms "
                   f"| {thr:.1f} {unit} | {eff} | {r['first_call_s']:.1f} s |")
    return "\n".join(out)


def _lapack_deadlock_risk(counts) -> bool:
    import jaxlib

    version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    return (jax.devices()[0].platform == "cpu" and max(counts) > 1 and version < (0, 11)
            and len(os.sched_getaffinity(0)) <= 4)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smallest sizes (checks that it runs)")
    p.add_argument("--out", help="write all figures, device names and the JAX version to this JSON file")
    p.add_argument("--max-devices", type=int, default=8, help="largest device count measured (1, 2, 4, 8 up to this)")
    p.add_argument("--rollout-task", default=None, help="linear | peg | gear | square | mesh (default: peg on GPU, "
                   "linear on CPU)")
    p.add_argument("--train-task", default="linear", help="environment of the train-step grid (default linear)")
    p.add_argument("--T", type=int, default=None, help="control steps per rollout (default 100; --quick 10)")
    p.add_argument("--rollout-batch", type=int, default=None, help="strong scaling: total rollouts")
    p.add_argument("--rollout-per-device", type=int, default=None, help="weak scaling: rollouts per device")
    p.add_argument("--train-seeds", type=int, default=None, help="strong scaling: seeds of the train grid")
    p.add_argument("--train-per-device", type=int, default=None, help="weak scaling: seeds per device")
    p.add_argument("--sgd-steps", type=int, default=None, help="S-step Adam steps (default 500; --quick 20)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip-train", action="store_true", help="rollouts only")
    a = p.parse_args(argv)
    vicjax.enable_compilation_cache()

    devs = jax.devices()
    gpu = devs[0].platform != "cpu"
    counts = [n for n in (1, 2, 4, 8) if n <= min(len(devs), a.max_devices)]
    big = gpu and not a.quick
    T = a.T or (10 if a.quick else 100)
    rtask = a.rollout_task or ("peg" if big else "linear")
    r_total = a.rollout_batch or (1024 if big else 8 * max(counts))
    r_per = a.rollout_per_device or (256 if big else 8)
    t_seeds = a.train_seeds or (8 if big else max(counts))
    t_per = a.train_per_device or (2 if big else 1)
    sgd = a.sgd_steps or (20 if a.quick else 500)

    info = dict(jax_version=jax.__version__, platform=devs[0].platform,
                device_kind=getattr(devs[0], "device_kind", devs[0].platform), device_count=len(devs),
                devices=[str(d) for d in devs[: max(counts)]], host=platform.node(), quick=a.quick, T=T,
                rollout_task=rtask, train_task=a.train_task, counts=counts)
    print(f"# scaling on {info['device_kind']} x{len(devs)} (counts {counts}), jax {jax.__version__}")
    rows = bench_rollouts(make_task(rtask, T), counts, r_total, r_per, a.repeats)
    if not a.skip_train and _lapack_deadlock_risk(counts):
        print("# train grid skipped: jaxlib <= 0.10's CPU LAPACK kernels deadlock when several host devices run a "
              "batched Cholesky at once on <= 4 cores (tests/test_sharding.py); rollouts only")
        info["train_skipped"] = "jaxlib <= 0.10 CPU LAPACK ParallelBatchMap deadlock with host devices"
    elif not a.skip_train:
        rows += bench_train(make_task(a.train_task, T), counts, t_seeds, t_per, a.repeats, sgd)
    print(table(rows))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(info=info, rows=rows), f, indent=2)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
