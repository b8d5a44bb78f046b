"""MJX rollout speed: model variants (solver / contact numerics) and a per-stage profile.

Two measurements in ONE process:

1. **Variants.** The whole environment rollout of ``bench_rollout.py`` (``opspace``
   weak-hybrid controller at every 2 ms substep, F/T sensing and filter, trial
   randomisation, the scripted spiral policy; ``jax.vmap`` over the batch inside one
   ``jax.jit``), for the reference solver settings (``baseline``), the shipped files
   (``shipped``) and other solver / contact settings (:data:`VARIANTS`), each at its batch
   sizes. Every
   executable is compiled first, all of them concurrently in a thread pool (XLA compiles
   outside the GIL, so on a many-core host the compiles overlap), then timed one after
   the other (best of ``--repeats`` after a warm-up). The condition is an argument of the
   compiled rollout, so one executable is timed from two starts (``free`` only for
   ``baseline`` and ``shipped``): ``free`` (the task's
   start, 30 mm / 20 mm above the goal: the first second is free-space motion, the
   setting of ``bench_rollout.py``) and ``contact`` (the tip 0.5 mm above the goal's
   entrance, pressing and searching from t = 0: contact in every step). Each row also
   reports the deepest penetration and the mean final tip depth, so a variant that
   changes the physics shows.
2. **Stages.** One MJX physics step split into its stages (position: kinematics, COM,
   composite inertia, mass-matrix factor; collision; constraint assembly; velocity /
   actuation / smooth acceleration; constraint solver; F/T sensor (``sensor_acc``:
   ``rne_postconstraint``); implicitfast integration; the weak-hybrid controller and the
   F/T bias), each jitted and vmapped on its own over a batch of seated, pressed states
   and scanned ``--stage-reps`` times, next to the full substep (controller + ``mjx.step``
   + F/T reading). Separately jitted stages lose XLA's cross-stage fusion, so their sum
   is close to, not equal to, the full step.

Variants (:data:`VARIANTS`, applied to the task's ``MjModel`` before ``mjx.put_model``;
the shipped scenes are not changed by this script):

- ``baseline``: the reference settings (:data:`BASE`: Newton, 6 iterations, 8
  line-search, pyramidal cones, every contact slot gets constraint rows).
- ``ls4``: Newton with ``ls_iterations = 4``.
- ``it3ls4``: Newton with ``iterations = 3``, ``ls_iterations = 4`` (not shipped: an impact
  in ``tests/test_sim.py``'s rollouts then penetrates 1.3 mm; see ``mjcf/README.md``).
- ``mcp``: custom numeric ``max_contact_points = MCP[task]``: only the most-penetrating
  contacts of each step get constraint rows (top-k on ``dist``); exact as long as no more
  than that many contacts penetrate at once (:data:`MCP`).
- ``elliptic``: elliptic friction cones (3 constraint rows per condim-3 contact, not 4).
  Not in the defaults: MJX's Newton step then builds a dense ``nefc x nefc`` cone-Hessian
  matrix per environment (a Python loop over the contacts), ~3 GB per solver iteration at
  batch 8192 for ``peg``.
- ``cg``: the CG solver instead of Newton.
- ``best``: ``mcp`` + ``it3ls4``.
- ``mcp_it2ls4``, ``mcp_it1ls4``: ``mcp`` with Newton 2 / 4 and 1 / 4. With one
  iteration MJX runs no solver ``while_loop`` at all (one Newton step from the warm
  start), so a GPU step has no host round trip for the loop's predicate: the variants
  say what the loop costs at small batches (the train step's 4 rollouts) and what it
  does to penetration (min dist column).
- ``mcp_tol1e-6``, ``mcp_tol1e-5``, ``mcp_tol1e-4``: ``mcp`` with the Newton solver's
  ``tolerance`` (MuJoCo's default, and the scenes', 1e-8) raised: the loop stops once an
  iteration improves the cost, or the gradient is, below it (every lane of the batch), so
  the variants say how many of the 6 iterations a float32 step needs and what fewer cost in
  penetration.
- ``mcp_it8``, ``mcp_it12``: ``mcp`` with the Newton cap raised to 8 / 12 iterations (at
  a first contact of many coincident box-box points 6 iterations can leave the forces far
  from converged and kick the part off, a rare runaway sample of ``gear``; 8 nearly, 12
  fully converge): what the fix costs.
- ``shipped``: the model files as shipped (``mjcf/README.md``: the baseline's solver with
  ``max_contact_points``, i.e. ``mcp``).

    python benchmarks/bench_mjx_profile.py --quick --out /tmp/p.json           # CPU smoke
    python benchmarks/bench_mjx_profile.py --out mjx_profile_gpu.json          # GPU, < 5 min

Device-agnostic: runs on ``jax.devices()[0]``. Defaults on a GPU: ``peg`` baseline,
it3ls4, best and shipped (= mcp) at 8192, baseline and shipped at 1024; ``mesh``
baseline / shipped at 1024 and 8192; ``gear`` and ``square`` baseline / shipped at 4096;
T = 6 control steps (150 physics steps) per rollout, one timed call per start after a
warm-up; stage profiles of ``peg`` baseline / shipped at 8192. On the
CPU: ``peg`` baseline, it3ls4, best, shipped at batch 16, T = 4, two timed calls. ``--quick``: ``peg`` baseline
and shipped at batch 8 (CPU) / 1024 (GPU), with their stage profiles.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import platform
import re
import time
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from vicjax._mjx import mjx

from vicjax import control as ctl
from vicjax.sim import build, gearset, load_task, scripted
from vicjax.sim.env import TOOL_IN_GOAL, host_site, ik, make_env
from vicjax.sim.tasks import mjcf_path, task_from_model

# max_contact_points per task: above the most contacts seen penetrating at once over the
# scripted strategies' rollouts (nominal and randomised: at most 36 for the gear set).
MCP = {"peg": build.PEG["max_contact_points"], "gear": gearset.MAX_CONTACT_POINTS,
       "square": gearset.MAX_CONTACT_POINTS, "mesh": gearset.MAX_CONTACT_POINTS}

_SOLVER3 = dict(iterations=3, ls_iterations=4)
# Every variant but "shipped" starts from the reference settings (BASE) and changes what it
# names; "shipped" is the model files as they are.
BASE = dict(iterations=6, ls_iterations=8, cone="pyramidal", solver="newton", max_contact_points=None)
VARIANTS = {
    "baseline": {},
    "ls4": dict(ls_iterations=4),
    "it3ls4": dict(_SOLVER3),
    "mcp": dict(max_contact_points="task"),
    "elliptic": dict(cone="elliptic"),
    "cg": dict(solver="cg"),
    "best": dict(_SOLVER3, max_contact_points="task"),
    "mcp_it2ls4": dict(iterations=2, ls_iterations=4, max_contact_points="task"),
    "mcp_it1ls4": dict(iterations=1, ls_iterations=4, max_contact_points="task"),
    "mcp_tol1e-6": dict(tolerance=1e-6, max_contact_points="task"),
    "mcp_tol1e-5": dict(tolerance=1e-5, max_contact_points="task"),
    "mcp_tol1e-4": dict(tolerance=1e-4, max_contact_points="task"),
    "mcp_it8": dict(iterations=8, max_contact_points="task"),
    "mcp_it12": dict(iterations=12, max_contact_points="task"),
    "shipped": None,
}

_CONE = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_SOLVER = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}


def variant_task(name: str, variant: str):
    """The task ``name`` with the settings of ``VARIANTS[variant]`` over :data:`BASE` (a
    fresh ``Task``; ``"shipped"``: the shipped model unchanged)."""
    base = load_task(name)
    if VARIANTS[variant] is None:
        return base
    opts = dict(BASE, **VARIANTS[variant])
    xml = mjcf_path(base.spec.file).read_text()
    xml = re.sub(r"\s*<custom>.*?</custom>", "", xml, flags=re.S)  # drop shipped numerics
    mcp = opts.pop("max_contact_points")
    if mcp is not None:
        mcp = MCP[name] if mcp == "task" else int(mcp)
        xml, n = re.subn(r"</mujoco>\s*$", f'  <custom><numeric name="max_contact_points" data="{mcp}"/></custom>\n'
                         "</mujoco>\n", xml)
        assert n == 1
    m = mujoco.MjModel.from_xml_string(xml)
    m.opt.cone = _CONE[opts.pop("cone")]
    m.opt.solver = _SOLVER[opts.pop("solver")]
    for k, v in opts.items():
        setattr(m.opt, k, v)
    return task_from_model(base.spec, m)


def contact_condition(env, cond, height: float = 0.0005):
    """``cond`` with the start moved to the tip ``height`` above the goal's entrance."""
    gp, gR = host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))
    q0 = ik(env.task, gp + (height + 0.0) * gR[:, 2], gR @ TOOL_IN_GOAL, q_init=np.asarray(cond.q_star, float))
    return cond._replace(q0=jnp.asarray(q0, jnp.float32))


# ------------------------------------------------------------------------- variants ---
def _compile(fn, *args):
    t0 = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile()
    return exe, time.perf_counter() - t0


def rollout_job(env, batch: int):
    """``(compile thunk, starts)``: the thunk lowers + compiles the batched rollout of the
    spiral policy (pressing from t = 0) and returns ``(executable, compile seconds)``."""
    cond = env.default_condition()
    pol, params = scripted.spiral_search(env, cond)
    params = params._replace(t_search=jnp.float32(0.0))
    starts = {"contact": contact_condition(env, cond), "free": cond}

    def run(key, c):
        s, info = env.rollout_info(pol, params, key, batch, c)
        depth = -info.tip_local[:, -1, 2]
        return dict(success=s.success.mean(), min_dist=info.min_dist.min(), depth=depth.mean())

    return (lambda: _compile(run, jax.random.key(0), cond)), starts


def time_rollout(exe, starts, env, batch: int, repeats: int) -> list[dict]:
    rows = []
    steps = batch * env.T * env.n_substeps
    jax.block_until_ready(exe(jax.random.key(1), starts["contact"]))  # warm-up
    for sname, c in starts.items():
        times = []
        for r in range(repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(exe(jax.random.key(2 + r), c))
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append(dict(start=sname, seconds=best, steps_per_s=steps / best,
                         min_dist_mm=1e3 * float(out["min_dist"]), final_depth_mm=1e3 * float(out["depth"]),
                         success_rate=float(out["success"])))
    return rows


# --------------------------------------------------------------------------- stages ---
def _stages(env):
    """``{name: fn(m, d) -> d}``: one physics substep of the environment, in stages."""
    from mujoco.mjx._src import collision_driver, constraint, forward, sensor, smooth, solver

    arm, cond = env.arm, env.default_condition()
    u = jnp.asarray([0.0, 0.0, -5.0, 0.0, 0.0, 0.0], jnp.float32)

    def controller(m, d):
        tau = ctl.command(env.control, d, u, cond.q_star, arm, env.gains)
        ft = env.ft_reading(m, d)
        return d.replace(ctrl=tau.astype(d.ctrl.dtype), qfrc_applied=d.qfrc_applied.at[:6].add(1e-9 * ft))

    def position(m, d):
        return smooth.factor_m(m, smooth.crb(m, smooth.com_pos(m, smooth.kinematics(m, d))))

    def constraint_rows(m, d):
        return smooth.transmission(m, constraint.make_constraint(m, d))

    def velocity_accel(m, d):
        d = sensor.sensor_vel(m, forward.fwd_velocity(m, sensor.sensor_pos(m, d)))
        return forward.fwd_acceleration(m, forward.fwd_actuation(m, d))

    def full(m, d):
        return controller(m, mjx.step(m, controller(m, d)))  # command, step, F/T reading

    return {
        "position (kinematics, com, crb, factor_m)": position,
        "collision": collision_driver.collision,
        "constraint rows (make_constraint)": constraint_rows,
        "velocity + actuation + smooth acc": velocity_accel,
        "constraint solver": solver.solve,
        "F/T sensor (sensor_acc)": sensor.sensor_acc,
        "integrator (implicitfast)": forward.implicit,
        "controller + F/T bias": controller,
        "FULL substep (controller + mjx.step + F/T)": full,
    }


def seated_states(env, batch: int, key, abstract: bool = False):
    """A batch of full MJX data, the part seated, the arm pressing 5 N down (``mjx.forward``);
    ``abstract``: only its shapes (``jax.eval_shape``, nothing compiled)."""
    m = env.task.model
    cond = env.default_condition()
    q = cond.q_star + 2e-4 * jax.random.normal(key, (batch, 7))

    def one(qi):
        d = env._initial_data(m, qi)
        u = jnp.asarray([0.0, 0.0, -5.0, 0.0, 0.0, 0.0], jnp.float32)
        tau = ctl.command(env.control, d, u, cond.q_star, env.arm, env.gains)
        return mjx.forward(m, d.replace(ctrl=tau.astype(d.ctrl.dtype)))

    fn = jax.vmap(one)
    return jax.eval_shape(fn, q) if abstract else jax.jit(fn)(q)


def stage_jobs(env, batch: int, reps: int) -> dict:
    """``{stage: compile thunk}`` of the stage profile of ``env`` (lowered on the input
    states' shapes) and a thunk computing those input states."""
    m = env.task.model
    shapes = seated_states(env, batch, jax.random.key(0), abstract=True)
    thunks = {}
    for name, fn in _stages(env).items():
        def scanned(d, fn=fn):
            return jax.lax.scan(lambda c, _: (fn(m, c), None), d, None, length=reps)[0]

        thunks[name] = (lambda f=scanned: _compile(jax.vmap(f), shapes))
    return thunks, (lambda: (jax.block_until_ready(seated_states(env, batch, jax.random.key(0))), 0.0))


def time_stage(exe, d0, reps: int, repeats: int) -> float:
    """Microseconds per batched physics step of a compiled stage scan."""
    jax.block_until_ready(exe(d0))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(exe(d0))
        times.append(time.perf_counter() - t0)
    return 1e6 * min(times) / reps


def run_all(jobs, stages, T: int, repeats: int, reps: int, workers: int, progress=lambda *a: None):
    """Compile every rollout job ``(task, variant, batch)`` and every stage profile
    concurrently, then time them one after the other; ``progress(rows, stage_rows,
    compile_wall)`` is called after each result (the partial results are written out)."""
    envs = {}

    def env_of(task, var, T_):
        if (task, var, T_) not in envs:
            envs[task, var, T_] = make_env(variant_task(task, var), control="opspace", T=T_)
        return envs[task, var, T_]

    thunks, starts = {}, {}
    for task, var, b in jobs:
        thunks["roll", task, var, b], starts[task, var, b] = rollout_job(env_of(task, var, T), b)
    for task, var, b in stages:
        st, d0_thunk = stage_jobs(env_of(task, var, 1), b, reps)
        thunks["input", task, var, b] = d0_thunk
        for name, th in st.items():
            thunks["stage", task, var, b, name] = th
    t0 = time.perf_counter()
    def safe(th):
        try:
            return th()
        except Exception as e:  # noqa: BLE001  (a variant that fails to compile is reported, not fatal)
            return e, float("nan")

    with cf.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futs = {k: pool.submit(safe, th) for k, th in thunks.items()}
        compiled = {k: f.result() for k, f in futs.items()}
    failed = [dict(job=[str(x) for x in k], error=repr(v[0])[:300]) for k, v in compiled.items()
              if isinstance(v[0], Exception)]
    for f in failed:
        print("FAILED to compile:", f, flush=True)
    wall = time.perf_counter() - t0
    print(f"compiled {len(compiled)} programs in {wall:.1f} s wall ({workers} threads)", flush=True)
    progress([], [], wall)

    rows = []
    for task, var, b in jobs:
        exe, csec = compiled["roll", task, var, b]
        env = env_of(task, var, T)
        d = mjx.make_data(env.task.model)
        st = starts[task, var, b]
        if var not in ("baseline", "shipped"):
            st = {"contact": st["contact"]}
        if isinstance(exe, Exception):
            continue
        try:
            timed = time_rollout(exe, st, env, b, repeats)
        except Exception as e:  # noqa: BLE001  (e.g. out of device memory: report and go on)
            print(f"FAILED {task} {var} {b}: {e!r}"[:300], flush=True)
            continue
        for r in timed:
            row = dict(task=task, variant=var, batch=b, compile_s=csec, nefc=int(d._impl.efc_J.shape[0]),
                       ncon=int(d._impl.contact.dist.size), **r)
            rows.append(row)
            progress(rows, [], wall)
            print(f"{task:6s} {var:9s} batch {b:6d} {r['start']:7s}: {r['steps_per_s']:12,.0f} steps/s  "
                  f"(compile {csec:.0f} s; nefc {row['nefc']}; min dist {r['min_dist_mm']:.3f} mm; "
                  f"depth {r['final_depth_mm']:.2f} mm)", flush=True)
    stage_rows = []
    for task, var, b in stages:
        d0 = compiled["input", task, var, b][0]
        if isinstance(d0, Exception):
            continue
        ncon_pen = int(np.asarray((d0._impl.contact.dist < 0).sum(-1)).max())
        block = []
        for name in _stages(env_of(task, var, 1)):
            exe, csec = compiled["stage", task, var, b, name]
            try:
                us = time_stage(exe, d0, reps, repeats) if not isinstance(exe, Exception) else float("nan")
            except Exception as e:  # noqa: BLE001
                print(f"FAILED stage {task} {var} {b} {name}: {e!r}"[:300], flush=True)
                us = float("nan")
            block.append(dict(task=task, variant=var, batch=b, stage=name, us_per_step=us,
                              ns_per_env_step=1e3 * us / b, compile_s=csec, penetrating_contacts=ncon_pen))
            print(f"stage {task:6s} {var:9s} batch {b:6d}  {name:44s} {us:10.1f} us/step  "
                  f"({1e3 * us / b:8.2f} ns per env-step)", flush=True)
        for r in block:
            r["share_of_full"] = r["us_per_step"] / block[-1]["us_per_step"]
        stage_rows += block
        progress(rows, stage_rows, wall)
    return rows, stage_rows, wall


# ----------------------------------------------------------------------------- main ---
def default_jobs(gpu: bool, quick: bool):
    """``(rollout jobs, stage profiles)``, each a list of ``(task, variant, batch)``."""
    if quick:
        b = 1024 if gpu else 8
        return [("peg", v, b) for v in ("baseline", "shipped")], [("peg", "baseline", b), ("peg", "shipped", b)]
    if not gpu:
        jobs = [("peg", v, 16) for v in ("baseline", "it3ls4", "best", "shipped")]
        return jobs, [("peg", "baseline", 16), ("peg", "shipped", 16)]
    jobs = [("peg", v, 8192) for v in ("baseline", "it3ls4", "best", "shipped")]  # shipped = mcp
    jobs += [("peg", v, 1024) for v in ("baseline", "shipped")]
    jobs += [("mesh", v, b) for v in ("baseline", "shipped") for b in (1024, 8192)]
    jobs += [(t, v, 4096) for t in ("gear", "square") for v in ("baseline", "shipped")]
    stages = [("peg", "baseline", 8192), ("peg", "shipped", 8192)]
    return jobs, stages


def _parse_jobs(s: str):
    out = []
    for item in s.split(","):
        t, v, b = item.split(":")
        out.append((t, v, int(b)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI / smoke)")
    ap.add_argument("--jobs", default=None, help="rollout jobs task:variant:batch,... (default: by device)")
    ap.add_argument("--stages", default=None, help="stage profiles task:variant:batch,... ('' = none)")
    ap.add_argument("--T", type=int, default=None, help="control steps per rollout (25 physics steps each)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per start (default 1 GPU, 2 CPU)")
    ap.add_argument("--stage-reps", type=int, default=None, help="scan length of a stage profile")
    ap.add_argument("--workers", type=int, default=None, help="compile threads (default: CPU count, <= jobs)")
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args(argv)

    dev = jax.devices()[0]
    gpu = dev.platform != "cpu"
    jobs, stages = default_jobs(gpu, args.quick)
    if args.jobs is not None:
        jobs = _parse_jobs(args.jobs) if args.jobs else []
    if args.stages is not None:
        stages = _parse_jobs(args.stages) if args.stages else []
    T = args.T or (4 if (args.quick or not gpu) else 6)
    repeats = args.repeats or (1 if gpu else 2)
    reps = args.stage_reps or (10 if gpu else 5)
    workers = args.workers or max(1, min((os.cpu_count() or 1) - 2, 16))
    t_start = time.perf_counter()
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, T = {T}", flush=True)

    def report(rows, stage_rows, compile_wall, final=False):
        lines = ["| task | variant | batch | start | physics steps/s | vs baseline | nefc | compile (s) | "
                 "min dist (mm) | final depth (mm) |", "|---|---|---|---|---|---|---|---|---|---|"]
        base = {(r["task"], r["batch"], r["start"]): r["steps_per_s"] for r in rows if r["variant"] == "baseline"}
        for r in rows:
            b = base.get((r["task"], r["batch"], r["start"]))
            r["vs_baseline"] = r["steps_per_s"] / b if b else float("nan")
            lines.append(f"| {r['task']} | {r['variant']} | {r['batch']} | {r['start']} | {r['steps_per_s']:,.0f} | "
                         f"{r['vs_baseline']:.2f}x | {r['nefc']} | {r['compile_s']:.0f} | {r['min_dist_mm']:.3f} | "
                         f"{r['final_depth_mm']:.2f} |")
        table = "\n".join(lines)
        slines = ["| task | variant | batch | stage | us per batched step | ns per env-step | share of full |",
                  "|---|---|---|---|---|---|---|"]
        for r in stage_rows:
            slines.append(f"| {r['task']} | {r['variant']} | {r['batch']} | {r['stage']} | "
                          f"{r['us_per_step']:,.1f} | {r['ns_per_env_step']:.2f} | {100 * r['share_of_full']:.0f}% |")
        stable = "\n".join(slines)
        total = time.perf_counter() - t_start
        if final:
            print()
            print(f"device: {dev.device_kind}; T = {T} ({T * 25} physics steps per rollout); compile wall "
                  f"{compile_wall:.0f} s; total {total:.0f} s")
            print(table)
            print()
            print(stable)
        if args.out:
            out = dict(device=str(dev.device_kind), platform=dev.platform, jax=jax.__version__,
                       mujoco=mujoco.__version__, host=platform.node(), cpu_count=os.cpu_count(), T=T,
                       stage_reps=reps, compile_wall_s=compile_wall, total_s=total, complete=final,
                       variants={k: (None if v is None else {kk: str(vv) for kk, vv in v.items()})
                                 for k, v in VARIANTS.items()},
                       base=BASE, mcp=MCP, rows=rows, stages=stage_rows, table=table, stage_table=stable)
            Path(args.out).write_text(json.dumps(out, indent=1, default=float))
            if final:
                print("wrote", args.out)

    rows, stage_rows, compile_wall = run_all(jobs, stages, T, repeats, reps, workers, report)
    report(rows, stage_rows, compile_wall, final=True)
    return rows, stage_rows


if __name__ == "__main__":
    main()
