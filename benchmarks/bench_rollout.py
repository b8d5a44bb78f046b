"""Physics steps/s of the batched MJX rollout vs native MuJoCo (``mujoco.rollout``).

MJX: the full environment rollout (weak-hybrid controller evaluated every 2 ms substep,
F/T sensing, filter, trial randomisation) of the scripted spiral strategy, ``jax.vmap``
over the batch, one ``jax.jit``; timed after a warm-up call, ``block_until_ready``.
Compile time is that of the first call (lower + compile), reported separately.

Native: ``mujoco.rollout`` of the same MJCF model over all CPU threads, open loop (the
controller is not evaluated: native gets the easier job), in two states: ``free`` (arm
at the start pose, zero command: no contact) and ``contact`` (peg seated in the hole,
pressed down with a constant 10 N command: active contacts every step).

    python benchmarks/bench_rollout.py --quick --out /tmp/r.json
    python benchmarks/bench_rollout.py --task peg --out rollout_gpu.json   # on the GPU

Device-agnostic: runs on ``jax.devices()[0]``. Defaults: batches 1,4,16 on the CPU,
1024,16384 on a GPU (each batch size is one compile; ``--batches 1024,4096,16384`` for more).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from vicjax.sim import load_task, scripted
from vicjax.sim.env import make_env


def bench_mjx(env, batch: int, repeats: int) -> dict:
    cond = env.default_condition()
    pol, params = scripted.spiral_search(env, cond)
    fn = jax.jit(lambda k: env.rollout(pol, params, k, batch, cond))
    t0 = time.perf_counter()
    compiled = fn.lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(jax.random.key(1)))  # warm-up
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(jax.random.key(2 + r)))
        times.append(time.perf_counter() - t0)
    steps = batch * env.T * env.n_substeps
    best = min(times)
    return dict(batch=batch, compile_s=compile_s, seconds=best, steps_per_s=steps / best,
                success_rate=float(np.mean(np.asarray(out.success))))


def bench_native(env, batch: int, nstep: int, state: str, repeats: int) -> dict:
    m = env.task.mj_model
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d = mujoco.MjData(m)
    cond = env.default_condition()
    q = np.asarray(cond.q0 if state == "free" else cond.q_star, float)
    d.qpos[list(env.task.qpos_adr)] = q
    mujoco.mj_forward(m, d)
    ctrl = np.zeros(m.nu)
    if state == "contact":
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, env.task.tcp_site)
        ctrl = (jp.T @ np.array([0.0, 0.0, -10.0]))[list(env.task.dof_adr)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s0, spec)
    init = np.tile(s0, (batch, 1))
    control = np.tile(ctrl, (batch, nstep, 1))
    mj_rollout.rollout(m, datas, init, control)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mj_rollout.rollout(m, datas, init, control)
        times.append(time.perf_counter() - t0)
    best = min(times)
    return dict(batch=batch, state=state, threads=nthread, seconds=best, steps_per_s=batch * nstep / best)


def batch_sizes(args, gpu: bool, cpu_default: list[int], gpu_default: list[int]) -> list[int]:
    """Batch sizes from ``--batches``, else the ``--quick`` sizes, else the device's defaults."""
    if args.batches:
        return [int(b) for b in args.batches.split(",")]
    if args.quick:
        return [1024] if gpu else [2]
    return gpu_default if gpu else cpu_default


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="peg")
    ap.add_argument("--quick", action="store_true", help="small sizes (CI / smoke)")
    ap.add_argument("--batches", type=str, default=None, help="comma-separated batch sizes")
    ap.add_argument("--T", type=int, default=None, help="control steps per rollout (25 physics steps each)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args(argv)

    dev = jax.devices()[0]
    gpu = dev.platform != "cpu"
    batches = batch_sizes(args, gpu, [1, 4, 16], [1024, 16384])  # one compile per batch size
    T = args.T or (4 if args.quick else 20)
    env = make_env(load_task(args.task), control="opspace", T=T)

    rows = []
    for b in batches:
        r = bench_mjx(env, b, args.repeats)
        rows.append(dict(kind="mjx", **r))
        print(f"mjx   batch {b:6d}: {r['steps_per_s']:12.0f} steps/s  (compile {r['compile_s']:.1f} s)", flush=True)
    # native cost is linear in the batch: cap it so the GPU run stays short
    nat_batches = sorted({b for b in batches if b <= 1024} | ({64} if not args.quick else set()) | {min(batches)})
    nat_batches = [b for b in nat_batches if b <= 1024] or [64]
    nstep = T * env.n_substeps
    for state in ("free", "contact"):
        for b in nat_batches:
            r = bench_native(env, b, nstep, state, args.repeats)
            rows.append(dict(kind="native", **r))
            print(f"native {state:7s} batch {b:6d}: {r['steps_per_s']:12.0f} steps/s ({r['threads']} threads)",
                  flush=True)

    print()
    print(f"| task | engine | batch | physics steps/s | compile (s) | device |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        eng = "MJX (jit+vmap)" if r["kind"] == "mjx" else f"MuJoCo rollout ({r['state']}, {r['threads']} thr)"
        comp = f"{r['compile_s']:.1f}" if r["kind"] == "mjx" else "-"
        where = str(dev.device_kind) if r["kind"] == "mjx" else platform.processor() or "cpu"
        print(f"| {args.task} | {eng} | {r['batch']} | {r['steps_per_s']:,.0f} | {comp} | {where} |")
    result = dict(task=args.task, device=str(dev), device_kind=dev.device_kind, platform=dev.platform,
                  jax=jax.__version__, mujoco=mujoco.__version__, cpu_count=os.cpu_count(), T=T,
                  substeps=env.n_substeps, timestep=float(env.task.mj_model.opt.timestep), rows=rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
