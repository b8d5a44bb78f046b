"""Physics steps/s of each gear-set task scene (``peg``, ``gear``, ``square``, ``mesh``).

The same measurement as ``bench_rollout.py`` (its :func:`bench_mjx`: the full batched
``opspace`` environment rollout of the scripted spiral strategy, one ``jax.jit``, timed
after a warm-up, best of ``--repeats``), for every task scene, next to ``peg``, with the
numbers that set the cost of a step: geoms, explicit contact pairs, and the contact slots
MJX evaluates every step (each candidate pair costs its full contact budget whether it
touches or not: box-box 4 slots, capsule-box 2).

    python benchmarks/bench_tasks.py --quick --out /tmp/tasks.json
    python benchmarks/bench_tasks.py --out tasks_gpu.json          # on the GPU

Device-agnostic: runs on ``jax.devices()[0]``. Defaults: batches 1,4 and T = 20 on the
CPU; batch 4096 and T = 20 on a GPU (one compile per task: the full run stays ~2 min).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import numpy as np
from vicjax._mjx import mjx

from vicjax.sim import load_task
from vicjax.sim.env import make_env

TASK_NAMES = ("peg", "gear", "square", "mesh")


def _bench_rollout():
    """``bench_rollout.py`` of this folder, as a module (its ``bench_mjx``)."""
    path = Path(__file__).with_name("bench_rollout.py")
    spec = importlib.util.spec_from_file_location("bench_rollout", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def scene_stats(task) -> dict:
    """Geoms, explicit pairs, DOFs, the MJX contact slots of a task's model (every pair's
    collision-function budget, computed every step) and the contacts that get constraint
    rows (fewer when the model sets the ``max_contact_points`` numeric) and the rows."""
    from mujoco.mjx._src import collision_driver

    m = task.mj_model
    d = mjx.make_data(task.model)
    slots = sum(collision_driver._COLLISION_FUNC[k.types].ncon * len(v)
                for k, v in collision_driver._geom_groups(m).items())
    return dict(ngeom=int(m.ngeom), npair=int(m.npair), nv=int(m.nv), contact_slots=int(slots),
                constraint_contacts=int(d._impl.contact.dist.size), nefc=int(d._impl.efc_J.shape[0]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma-separated task names")
    ap.add_argument("--quick", action="store_true", help="small sizes (CI / smoke)")
    ap.add_argument("--batches", type=str, default=None, help="comma-separated batch sizes")
    ap.add_argument("--T", type=int, default=None, help="control steps per rollout (25 physics steps each)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args(argv)

    br = _bench_rollout()
    dev = jax.devices()[0]
    gpu = dev.platform != "cpu"
    batches = br.batch_sizes(args, gpu, [1, 4], [4096])
    T = args.T or (4 if args.quick else 20)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]

    rows = []
    for name in tasks:
        task = load_task(name)
        stats = scene_stats(task)
        env = make_env(task, control="opspace", T=T)
        for b in batches:
            r = br.bench_mjx(env, b, args.repeats)
            rows.append(dict(task=name, **stats, **r))
            print(f"{name:7s} batch {b:6d}: {r['steps_per_s']:10.0f} steps/s  (compile {r['compile_s']:.1f} s; "
                  f"{stats['npair']} pairs, {stats['contact_slots']} contact slots)", flush=True)

    base = {r["batch"]: r["steps_per_s"] for r in rows if r["task"] == "peg"}
    lines = ["| task | geoms | pairs | contact slots | contacts with rows | constraint rows | batch | physics steps/s | "
             "cost per step vs peg | compile (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rel = base[r["batch"]] / r["steps_per_s"] if r["batch"] in base else float("nan")
        r["cost_vs_peg"] = rel
        lines.append(f"| {r['task']} | {r['ngeom']} | {r['npair']} | {r['contact_slots']} | "
                     f"{r['constraint_contacts']} | {r['nefc']} | {r['batch']} | "
                     f"{r['steps_per_s']:.0f} | {rel:.2f}x | {r['compile_s']:.1f} |")
    table = "\n".join(lines)
    print()
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, T = {T} "
          f"({T * env.n_substeps} physics steps per rollout)")
    print(table)
    if args.out:
        out = dict(device=str(dev.device_kind), platform=dev.platform, jax=jax.__version__,
                   host=platform.node(), T=T, physics_steps_per_rollout=T * env.n_substeps, rows=rows,
                   table=table)
        Path(args.out).write_text(json.dumps(out, indent=1, default=float))
        print("wrote", args.out)
    return rows


if __name__ == "__main__":
    main()
