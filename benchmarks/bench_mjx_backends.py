"""MJX's two GPU backends in contact: the JAX backend against the Warp backend (``impl="warp"``).

For every task scene and batch size ``B``, one program per backend: a ``jax.lax.scan`` of ``N``
batched ``mjx.step`` calls (``jax.vmap`` over the batch) under ``jax.jit``, started from the same
``B`` states and held at the same fixed control, so every step is in contact:

- **Start state** (native MuJoCo, float64, on the host): the arm at the nominal condition's goal IK
  solution (``MJXEnv.default_condition().q_star``: the held part's tip ``goal_depth`` into the
  hole), the control a constant joint torque ``tau = J_tcp^T [0, 0, -push, 0, 0, 0]`` (a downward
  push of ``--push`` newtons at the tool-centre point through the site Jacobian; the arm's weight is
  compensated by the scenes' body ``gravcomp``), stepped ``--settle`` physics steps with
  ``mujoco.mj_step`` until the part rests in the hole, pressed. Copy ``b`` of the batch adds
  ``N(0, --qvel-noise)`` (rad/s) to the joint velocities (copy 0 unperturbed; the same arrays for
  both backends).
- **Reference**: the same ``N`` steps from the unperturbed start stepped by native MuJoCo (float64).
- **Timing**: the compiled program is called once (warm-up), then ``--repeats`` times with
  ``block_until_ready``; the best is reported as ``step_ms`` (its time / ``N``: the latency of one
  batched physics step) and ``steps_per_s`` (``B * N`` / time). ``compile_s``: tracing and
  lowering, XLA compilation and, for Warp, the kernel build of the first call (first call minus a
  timed call). The JAX backend's programs are compiled concurrently in a thread pool while the Warp
  programs' first calls run (``compile_workers`` in the output); the timed calls run one at a time.
- **Agreement** (per task and batch, Warp against JAX from the same start): the largest absolute
  difference of the final ``qpos`` (rad, all joints and copies), of the held part's tip depth
  below the goal's entrance (mm), the mean count of penetrating contacts (``dist < 0``) per copy,
  and each backend's copy 0 against the native float64 reference.
- **Determinism**: the warm-up call and the last timed call take the same input; ``bitwise_repeat``
  says whether their final ``qpos`` and ``qvel`` are bit-identical.

The Warp backend sizes its contact and constraint buffers per batch: ``naconmax`` (contacts of all
copies together) ``= B * nconmax`` and ``njmax`` (constraint rows per copy), from the most contacts
and rows the native reference saw (times ``--buffer-factor``) and MuJoCo Warp's defaults, whichever
is larger; a buffer that overflows is reported in the cell (``warp_nacon``, ``warp_nefc_max``).

Warp's CUDA-graph mode (``mjx.put_model(..., graph_mode=...)``, the members of
``warp.JaxCallableGraphMode``): a Warp cell for each of ``--graph-modes`` (default ``WARP``, MJX's
default on a GPU).

**Rollouts** (``--rollouts``): instead of the raw step, vicjax's own rollout
(``MJXEnv.rollout_info``) under ``make_env(task, search="twist", impl=...)`` for ``impl`` in
``--impls``: the task's scripted press-and-search strategy with a zero residual policy at its
mean action (``noise_scale=0``), ``T`` control steps of ``n_substeps`` physics steps, the default
condition and the task's trial randomisation, ``B`` trials for each of ``--rollout-batches`` from
the same key (so both backends get the same trials), ``--rollout-T`` control steps. The JAX
backend's programs are lowered and compiled ahead of time (in a thread pool, as above); the Warp
backend's are called through ``jax.jit`` (``compile_s``: the first call minus a timed call). Per cell: ``rollout_s`` (the best of
``--repeats`` timed calls of the jitted rollout of ``B`` trials), ``compile_s`` (as above), each
trial's insertion success and final tip depth, and against the JAX backend: how many trials
agree on success, the largest final ``qpos`` and depth differences. A ``nested`` cell per task
runs the rollout under an enclosing ``jax.vmap`` over 2 keys of 2 trials (as the train step
vmaps over conditions) and compares it the same way.

Needs ``warp-lang`` (``pip install "vicjax[warp]"``) and a CUDA GPU for ``--impls warp``; without them the
Warp cells are reported as skipped with the reason and the JAX backend is measured alone. The JAX
backend traces under ``jax.default_matmul_precision("highest")`` (as vicjax's environment does:
TF32 is too coarse for the scenes' clearances) unless ``--matmul-precision default``.

    python benchmarks/bench_mjx_backends.py --out benchmarks/results/mjx_backends_h100.json   # GPU
    python benchmarks/bench_mjx_backends.py --impls jax --tasks peg --batches 4 --steps 5      # CPU smoke
    python benchmarks/bench_mjx_backends.py --rollouts --tasks peg,gear \
        --out benchmarks/results/mjx_backends_rollouts_h100.json                             # GPU, rollouts
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import importlib.metadata as md
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

# Leave GPU memory for Warp's own allocations beside JAX's pool.
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.6")

import vicjax  # noqa: E402,F401  (XLA flags before jax starts)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from vicjax._mjx import mjx  # noqa: E402

from vicjax.sim import make_env  # noqa: E402

TASKS = ("peg", "gear", "square", "mesh")
BATCHES = (4, 64, 1024, 8192)
IMPLS = ("jax", "warp")


# ----------------------------------------------------------------------------- machine ---
def _version(dist: str) -> str | None:
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return None


def machine_info() -> dict:
    """The host, the accelerator (``nvidia-smi``) and the package versions."""
    gpu = None
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30)
        gpu = out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    dev = jax.devices()[0]
    return dict(
        gpu=gpu, jax_device=str(dev), jax_platform=dev.platform, python=platform.python_version(),
        cpu_count=os.cpu_count(), host=platform.node(),
        versions={k: _version(k) for k in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "mujoco-warp", "warp-lang")},
    )


def warp_status() -> tuple[bool, str | None]:
    """``(usable, reason if not)``: warp-lang importable, MJX's Warp path loaded, a CUDA device."""
    try:
        import warp  # noqa: F401
    except Exception as e:  # noqa: BLE001  (ImportError, or a RuntimeError of the native library)
        return False, f"warp-lang not importable: {e!r}"
    from mujoco.mjx import warp as mjxw

    if not mjxw.WARP_INSTALLED or mjxw.mujoco_warp is None:
        return False, "mujoco.mjx could not load its Warp backend (mujoco.mjx.warp.WARP_INSTALLED is False)"
    from mujoco.mjx._src.io import has_cuda_gpu_device

    if not has_cuda_gpu_device():
        return False, f"no CUDA device for JAX (devices: {jax.devices()})"
    return True, None


# ---------------------------------------------------------------------- start states ---
def contact_start(name: str, push: float, settle: int, steps: int) -> dict:
    """The pressed, seated start of task ``name`` and the native float64 reference run.

    Returns a dict with ``mj_model``, ``qpos [nq]``, ``qvel [nv]``, ``ctrl [nu]`` (float64), the
    goal frame (``goal_pos [3]``, ``goal_axis [3]``), the part tip site id, and the reference:
    ``ref_qpos [nq]`` after ``steps`` more steps, ``ref`` (contacts and depth along the way) and the
    most contacts / constraint rows seen (``max_ncon``, ``max_nefc``).
    """
    env = make_env(name)
    task, cond = env.task, env.default_condition()
    m = task.mj_model
    d = mujoco.MjData(m)
    qa, da = list(task.qpos_adr), list(task.dof_adr)
    arm_act = [int(np.flatnonzero(m.actuator_trnid[:, 0] == j)[0]) for j in
               (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"j{i}") for i in range(7))]
    d.qpos[qa] = np.asarray(cond.q_star, float)
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
    tau = np.concatenate([jp, jr])[:, da].T @ np.array([0.0, 0.0, -push, 0.0, 0.0, 0.0])
    ctrl = np.zeros(m.nu)
    ctrl[arm_act] = tau
    ctrl = np.clip(ctrl, m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1])
    d.ctrl[:] = ctrl
    goal_pos = d.site_xpos[task.goal_site].copy()
    goal_axis = d.site_xmat[task.goal_site].reshape(3, 3)[:, 2].copy()
    for _ in range(settle):
        mujoco.mj_step(m, d)
    depth = lambda: float(-(d.site_xpos[task.part_tip_site] - goal_pos) @ goal_axis)  # noqa: E731
    start = dict(qpos=d.qpos.copy(), qvel=d.qvel.copy(), act=d.act.copy(), qacc_warmstart=d.qacc_warmstart.copy())
    ncon0, depth0 = int(d.ncon), depth()
    if ncon0 == 0:
        raise RuntimeError(f"task {name!r}: no contact after {settle} settling steps (push {push} N)")
    ncons, npen, nefcs = [], [], []
    for _ in range(steps):
        mujoco.mj_step(m, d)
        ncons.append(int(d.ncon))
        npen.append(int((d.contact.dist[: d.ncon] < 0).sum()))
        nefcs.append(int(d.nefc))
    return dict(
        mj_model=m, ctrl=ctrl, goal_pos=goal_pos, goal_axis=goal_axis, tip_site=task.part_tip_site,
        arm_qpos_adr=qa, **start, ref_qpos=d.qpos.copy(), max_ncon=max(ncons + [ncon0]), max_nefc=max(nefcs),
        ref=dict(start_ncon=ncon0, start_depth_mm=1e3 * depth0, start_max_abs_qvel=float(np.abs(start["qvel"]).max()),
                 min_ncon=min(ncons), max_ncon=max(ncons), final_penetrating=npen[-1], final_depth_mm=1e3 * depth(),
                 nefc_max=max(nefcs)),
    )


# ------------------------------------------------------------------------- programs ---
def _precision(name: str):
    return contextlib.nullcontext() if name == "default" else jax.default_matmul_precision(name)


def build_cell(st: dict, impl: str, batch: int, steps: int, qvel_noise: float, seed: int, *,
               graph_mode: str = "WARP", buffer_factor: float = 6.0, precision: str = "highest") -> dict:
    """Model, batched start data and the jitted scan of ``steps`` batched ``mjx.step`` for one cell.

    Returns a dict with ``args`` (the program's arguments: the start data of ``B`` copies, for the
    JAX backend after the model), ``lowered`` (the lowered program; it returns the final data),
    ``lower_s`` and, for Warp, the buffer sizes.
    """
    m = st["mj_model"]
    info = {}
    if impl == "jax":
        mx = mjx.put_model(m, impl="jax")
        d1 = mjx.make_data(mx)
    else:
        from mujoco.mjx import warp as mjxw
        from mujoco.mjx.third_party.mujoco_warp._src import io as mjwp_io

        gm = getattr(mjxw.types.GraphMode, graph_mode)
        mx = mjx.put_model(m, impl="warp", graph_mode=gm)
        nconmax = max(mjwp_io._default_nconmax(m), int(np.ceil(buffer_factor * st["max_ncon"])))
        njmax = max(mjwp_io._default_njmax(m), int(np.ceil(buffer_factor * st["max_nefc"])))
        d1 = mjx.make_data(m, impl="warp", naconmax=batch * nconmax, njmax=njmax)
        info = dict(warp_nconmax_per_copy=nconmax, warp_naconmax=batch * nconmax, warp_njmax=njmax)
    rng = np.random.default_rng(seed)
    qvel = np.tile(st["qvel"], (batch, 1))
    qvel[1:] += qvel_noise * rng.standard_normal((batch - 1, m.nv))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    init = jax.jit(jax.vmap(lambda v: d1.replace(qpos=f32(st["qpos"]), qvel=v, ctrl=f32(st["ctrl"]),
                                                 qacc_warmstart=f32(st["qacc_warmstart"]))))
    data = jax.block_until_ready(init(f32(qvel)))
    vstep = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(model, d):
        return jax.lax.scan(lambda c, _: (vstep(model, c), None), d, None, length=steps)[0]

    # The JAX backend's model is an argument (as in vicjax's rollouts); the Warp backend's is closed
    # over (as in MJX's own Warp speed test): its model carries static launch settings.
    t0 = time.perf_counter()
    with _precision(precision):
        if impl == "jax":
            args, lowered = (mx, data), jax.jit(run).lower(mx, data)
        else:
            args, lowered = (data,), jax.jit(lambda d: run(mx, d)).lower(data)
    return dict(args=args, lowered=lowered, lower_s=time.perf_counter() - t0, **info)


def summarize(st: dict, impl: str, d, batch: int) -> dict:
    """Host copies of what the agreement figures need from final data ``d`` (``B`` copies)."""
    qpos = np.asarray(d.qpos, np.float64)
    tip = np.asarray(d.site_xpos[:, st["tip_site"]], np.float64)
    depth_mm = -1e3 * (tip - st["goal_pos"]) @ st["goal_axis"]
    out = dict(qpos=qpos, qvel=np.asarray(d.qvel), depth_mm=depth_mm)
    if impl == "jax":
        dist = np.asarray(d._impl.contact.dist)
        out["penetrating"] = (dist < 0).sum(-1)
    else:
        nacon = int(np.asarray(d._impl.nacon).reshape(-1)[0])
        dist = np.asarray(d._impl.contact__dist)[:nacon]
        wid = np.asarray(d._impl.contact__worldid)[:nacon]
        out["penetrating"] = np.bincount(wid[dist < 0], minlength=batch)[:batch]
        out["warp_nacon"] = nacon
        out["warp_nefc_max"] = int(np.asarray(d._impl.nefc).max())
    return out


def time_cell(exe, args, repeats: int) -> tuple[list[float], object, object]:
    """``(timed seconds, warm-up output, last output)`` of a compiled program."""
    first = jax.block_until_ready(exe(*args))
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(exe(*args))
        times.append(time.perf_counter() - t0)
    return times, first, out


def _bitwise(a, b) -> bool:
    return all(np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(a, b))


# ------------------------------------------------------------------------- rollouts ---
def _zero_residual(params, x, ft, t, eps):
    return jnp.zeros(6, jnp.float32)


def rollout_cells(args, result: dict, save) -> None:
    """The ``--rollouts`` benchmark (module docstring), appending to ``result["rollouts"]``."""
    from vicjax.sim.env import resolve_impl

    impls = [i for i in args.impls if i == "jax" or result["warp_available"]]
    envs = {(t, i): make_env(t, search="twist", impl=resolve_impl(i), T=args.rollout_T) for t in args.tasks for i in impls}
    key = jax.random.key(args.seed)
    cells = [(t, i, b) for t in args.tasks for b in args.rollout_batches for i in impls]
    cells += [(t, i, "nested") for t in args.tasks for i in impls]

    def program(env, b, lower=True):
        cond = env.default_condition()
        if b == "nested":
            f = lambda k: jax.vmap(lambda kk: env.rollout_info(_zero_residual, None, kk, 2, cond, 0.0))(  # noqa: E731
                jax.random.split(k, 2))
        else:
            f = lambda k: env.rollout_info(_zero_residual, None, k, b, cond, 0.0)  # noqa: E731
        if not lower:
            return f
        t0 = time.perf_counter()
        low = jax.jit(f).lower(key)
        return low, time.perf_counter() - t0

    built, errors = {}, {}
    with cf.ThreadPoolExecutor(max_workers=max(1, args.workers or os.cpu_count() or 1)) as pool:
        futs = {}
        for c in cells:
            t, i, b = c
            if i != "jax":
                continue
            try:
                low, lower_s = program(envs[(t, i)], b)
            except Exception as e:  # noqa: BLE001
                errors[c] = f"build: {type(e).__name__}: {e}"[:4000]
                continue

            def comp(low=low, lower_s=lower_s):
                t0 = time.perf_counter()
                return low.compile(), lower_s, time.perf_counter() - t0

            futs[c] = pool.submit(comp)
        for c in cells:
            t, i, b = c
            if i == "jax":
                continue
            try:  # called as users call it (jit), the first call tracing, compiling and building kernels
                exe = jax.jit(program(envs[(t, i)], b, lower=False))
                t0 = time.perf_counter()
                jax.block_until_ready(exe(key))
                built[c] = (exe, 0.0, 0.0, time.perf_counter() - t0)
                print(f"rollout warp {t} B={b}: first call {built[c][3]:.1f} s", flush=True)
            except Exception as e:  # noqa: BLE001
                errors[c] = f"{type(e).__name__}: {e}"[:4000]
                print(f"FAILED rollout warp {t} B={b}: {errors[c][:600]}", flush=True)
                traceback.print_exc()
        for c, f in futs.items():
            try:
                exe, lower_s, xla_s = f.result()
                built[c] = (exe, lower_s, xla_s, None)
            except Exception as e:  # noqa: BLE001
                errors[c] = f"compile: {type(e).__name__}: {e}"[:4000]

    outs = {}
    for c in cells:
        t, i, b = c
        row = dict(task=t, impl=i, batch=b if b != "nested" else "nested 2x2", T=envs[(t, i)].T,
                   n_substeps=envs[(t, i)].n_substeps)
        if c in errors:
            row["error"] = errors[c]
            result["rollouts"].append(row)
            save()
            continue
        exe, lower_s, xla_s, first_call = built[c]
        try:
            times, first, last = time_cell(exe, (key,), args.repeats)
        except Exception as e:  # noqa: BLE001
            row["error"] = f"run: {type(e).__name__}: {e}"[:4000]
            result["rollouts"].append(row)
            save()
            continue
        best = min(times)
        samples, info = last
        succ = np.asarray(samples.success).reshape(-1)
        depth = -1e3 * np.asarray(info.tip_local[..., -1, 2], np.float64).reshape(-1)
        qpos = np.asarray(info.final_qpos, np.float64).reshape(len(succ), -1)
        row.update(lower_s=lower_s, xla_compile_s=xla_s, first_call_s=first_call,
                   compile_s=lower_s + xla_s + (max(first_call - best, 0.0) if first_call else 0.0),
                   times_s=times, rollout_s=best, trials=len(succ),
                   physics_steps_per_s=len(succ) * envs[(t, i)].T * envs[(t, i)].n_substeps / best,
                   success=succ.astype(int).tolist(), success_rate=float(succ.mean()),
                   final_depth_mm=depth.tolist(), finite=bool(np.isfinite(qpos).all()),
                   min_dist_mm=float(1e3 * np.asarray(info.min_dist).min()),
                   bitwise_repeat=_bitwise((first[1].final_qpos,), (last[1].final_qpos,)))
        outs[c] = (succ, depth, qpos)
        jc = (t, "jax", b)
        if i != "jax" and jc in outs:
            sj, dj, qj = outs[jc]
            row["vs_jax"] = dict(success_agree=int((succ == sj).sum()), of=len(succ),
                                 final_depth_mm_maxabs=float(np.abs(depth - dj).max()),
                                 final_qpos_maxabs=float(np.abs(qpos - qj).max()))
        result["rollouts"].append(row)
        save()
        print(f"rollout {t:6s} {i:5s} B={row['batch']}: {best:.3f} s/rollout  compile {row['compile_s']:.1f} s  "
              f"success {row['success_rate']:.2f}  bitwise {row['bitwise_repeat']}"
              + (f"  vs jax {row['vs_jax']}" if "vs_jax" in row else ""), flush=True)


# ----------------------------------------------------------------------------- main ---
def _csv(s: str, typ=str):
    return tuple(typ(x) for x in s.split(",") if x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.split("\n")[2:]))
    ap.add_argument("--tasks", type=_csv, default=",".join(TASKS), help="comma-separated task names (default: %(default)s)")
    ap.add_argument("--batches", type=lambda s: _csv(s, int), default=",".join(map(str, BATCHES)),
                    help="comma-separated batch sizes (default: %(default)s)")
    ap.add_argument("--impls", type=_csv, default=",".join(IMPLS), help="jax and/or warp (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=200, help="physics steps N per timed call (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per cell, best reported (default: %(default)s)")
    ap.add_argument("--settle", type=int, default=250, help="native settling steps before the start (default: %(default)s)")
    ap.add_argument("--push", type=float, default=5.0, help="downward push at the tool-centre point, N (default: %(default)s)")
    ap.add_argument("--qvel-noise", type=float, default=1e-3,
                    help="std of the per-copy joint velocity perturbation, rad/s (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the per-copy perturbations (default: %(default)s)")
    ap.add_argument("--graph-modes", type=_csv, default="WARP",
                    help="Warp CUDA-graph modes (members of warp.JaxCallableGraphMode), a Warp cell for each "
                         "(default: %(default)s)")
    ap.add_argument("--buffer-factor", type=float, default=6.0,
                    help="Warp contact / constraint buffers: this times the most the native run saw (default: %(default)s)")
    ap.add_argument("--matmul-precision", default="highest", choices=("highest", "high", "default"),
                    help="jax.default_matmul_precision while tracing (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=None, help="threads compiling the JAX programs (default: CPU count)")
    ap.add_argument("--rollouts", action="store_true",
                    help="measure vicjax's rollouts under both backends instead of the raw step (module docstring)")
    ap.add_argument("--rollout-batches", type=lambda s: _csv(s, int), default="4,64",
                    help="trials per rollout with --rollouts (default: %(default)s)")
    ap.add_argument("--rollout-T", type=int, default=100,
                    help="control steps per rollout with --rollouts (default: %(default)s, the paper's)")
    ap.add_argument("--out", type=Path, default=None, help="write the results JSON here (also after every cell)")
    args = ap.parse_args(argv)
    bad = sorted(set(args.impls) - set(IMPLS))
    if bad:
        ap.error(f"--impls: unknown {bad}; choose from {list(IMPLS)}")
    if args.steps < 1 or args.repeats < 1 or min(args.batches, default=0) < 1:
        ap.error("--steps, --repeats and every batch must be positive")

    mach = machine_info()
    print(json.dumps(mach), flush=True)
    if mach["jax_platform"] != "gpu":
        print(f"note: no GPU for JAX ({mach['jax_device']}): timings are of the CPU", flush=True)
    warp_ok, warp_reason = warp_status() if "warp" in args.impls else (False, "not requested")
    if "warp" in args.impls and not warp_ok:
        print(f"note: Warp backend unavailable, measuring the JAX backend only: {warp_reason}", flush=True)
    result = dict(benchmark="bench_mjx_backends", machine=mach, steps=args.steps, repeats=args.repeats,
                  settle=args.settle, push_N=args.push, qvel_noise=args.qvel_noise, seed=args.seed,
                  graph_modes=list(args.graph_modes), buffer_factor=args.buffer_factor, matmul_precision=args.matmul_precision,
                  warp_available=warp_ok, warp_unavailable_reason=warp_reason, starts={}, cells=[], errors=[])

    def save():
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=1, default=float) + "\n")

    if args.rollouts:
        result = dict(benchmark="bench_mjx_backends --rollouts", machine=mach, repeats=args.repeats, seed=args.seed,
                      search="twist", policy="zero residual, noise_scale=0", warp_available=warp_ok,
                      warp_unavailable_reason=warp_reason, rollouts=[])
        rollout_cells(args, result, save)
        save()
        return result

    starts = {}
    for t in args.tasks:
        t0 = time.perf_counter()
        starts[t] = contact_start(t, args.push, args.settle, args.steps)
        result["starts"][t] = dict(starts[t]["ref"], host_s=time.perf_counter() - t0)
        print(f"start {t}: {starts[t]['ref']}", flush=True)
    save()

    # cells: (task, impl label, batch, graph mode)
    cells = []
    for t in args.tasks:
        for b in args.batches:
            if "jax" in args.impls:
                cells.append((t, "jax", b, None))
            if "warp" in args.impls:
                cells += [(t, "warp", b, gm) for gm in args.graph_modes]

    built, compiled, errors = {}, {}, {}
    workers = args.workers or os.cpu_count() or 1
    # JAX programs: lowered here (the tracing holds the GIL), compiled by the pool
    with cf.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futs = {}
        for c in cells:
            t, impl, b, gm = c
            if impl != "jax":
                continue
            try:
                built[c] = build_cell(starts[t], "jax", b, args.steps, args.qvel_noise, args.seed,
                                      precision=args.matmul_precision)
            except Exception as e:  # noqa: BLE001  (reported in the cell, the others go on)
                errors[c] = f"build: {e!r}"
                continue
            low = built[c]["lowered"]

            def comp(low=low):
                t0 = time.perf_counter()
                exe = low.compile()
                return exe, time.perf_counter() - t0

            futs[c] = pool.submit(comp)
        # Warp programs: lowered, compiled and called once (kernel build) while the pool compiles
        for c in cells:
            t, impl, b, gm = c
            if impl != "warp":
                continue
            if not warp_ok:
                errors[c] = f"skipped: {warp_reason}"
                continue
            try:
                bc = build_cell(starts[t], "warp", b, args.steps, args.qvel_noise, args.seed, graph_mode=gm,
                                buffer_factor=args.buffer_factor, precision=args.matmul_precision)
                t0 = time.perf_counter()
                exe = bc["lowered"].compile()
                bc["xla_compile_s"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                jax.block_until_ready(exe(*bc["args"]))
                bc["first_call_s"] = time.perf_counter() - t0
                built[c], compiled[c] = bc, exe
                print(f"warp {t} B={b} {gm}: lower {bc['lower_s']:.1f} s, XLA {bc['xla_compile_s']:.1f} s, "
                      f"first call {bc['first_call_s']:.1f} s", flush=True)
            except Exception as e:  # noqa: BLE001
                errors[c] = f"{type(e).__name__}: {e}"[:4000]
                print(f"FAILED warp {t} B={b} {gm}: {errors[c][:600]}", flush=True)
                traceback.print_exc()
        for c, f in futs.items():
            try:
                exe, sec = f.result()
                built[c]["xla_compile_s"] = sec
                compiled[c] = exe
            except Exception as e:  # noqa: BLE001
                errors[c] = f"compile: {e!r}"[:4000]
    result["compile_workers"] = workers
    n_jax = sum(1 for c in cells if c[1] == "jax")
    print(f"compiled {len(compiled)} programs ({n_jax} JAX programs on {workers} threads)", flush=True)

    # timed calls, one at a time
    outs = {}
    for c in cells:
        t, impl, b, gm = c
        row = dict(task=t, impl=impl, graph_mode=gm, batch=b, steps=args.steps)
        if c in errors:
            row["error"] = errors[c]
            result["cells"].append(row)
            save()
            continue
        bc, exe = built[c], compiled[c]
        try:
            times, first, last = time_cell(exe, bc["args"], args.repeats)
        except Exception as e:  # noqa: BLE001  (e.g. out of device memory)
            row["error"] = f"run: {type(e).__name__}: {e}"[:4000]
            result["cells"].append(row)
            print(f"FAILED {c}: {row['error'][:600]}", flush=True)
            save()
            continue
        best = min(times)
        first_call = bc.get("first_call_s")
        row.update(
            lower_s=bc["lower_s"], xla_compile_s=bc["xla_compile_s"],
            first_call_s=first_call,
            compile_s=bc["lower_s"] + bc["xla_compile_s"] + (max(first_call - best, 0.0) if first_call else 0.0),
            times_s=times, step_ms=1e3 * best / args.steps, steps_per_s=b * args.steps / best,
            bitwise_repeat=_bitwise((first.qpos, first.qvel), (last.qpos, last.qvel)),
        )
        row.update({k: bc[k] for k in ("warp_nconmax_per_copy", "warp_naconmax", "warp_njmax") if k in bc})
        s = summarize(starts[t], impl, last, b)
        ref = starts[t]["ref_qpos"]
        row.update(
            finite=bool(np.isfinite(s["qpos"]).all()),
            copy0_qpos_maxabs_vs_native=float(np.abs(s["qpos"][0] - ref).max()),
            depth_mm_mean=float(s["depth_mm"].mean()), depth_mm_min=float(s["depth_mm"].min()),
            depth_mm_max=float(s["depth_mm"].max()),
            penetrating_mean=float(s["penetrating"].mean()),
            in_contact_all_copies=bool((s["penetrating"] > 0).all()),
        )
        for k in ("warp_nacon", "warp_nefc_max"):
            if k in s:
                row[k] = s[k]
        if "warp_naconmax" in row:
            row["warp_overflow"] = bool(s["warp_nacon"] >= row["warp_naconmax"] or s["warp_nefc_max"] >= row["warp_njmax"])
        outs[c] = s
        jc = (t, "jax", b, None)
        if impl != "jax" and jc in outs:
            sj = outs[jc]
            row["vs_jax"] = dict(
                qpos_maxabs=float(np.abs(s["qpos"] - sj["qpos"]).max()),
                arm_qpos_maxabs=float(np.abs(s["qpos"][:, starts[t]["arm_qpos_adr"]]
                                             - sj["qpos"][:, starts[t]["arm_qpos_adr"]]).max()),
                depth_mm_maxabs=float(np.abs(s["depth_mm"] - sj["depth_mm"]).max()),
                penetrating_equal_fraction=float((s["penetrating"] == sj["penetrating"]).mean()),
            )
        result["cells"].append(row)
        save()
        print(f"{t:6s} {row['impl']:5s} {gm or '':6s} B={b:5d}: {row['step_ms']:8.3f} ms/step "
              f"{row['steps_per_s']:13,.0f} steps/s  compile {row['compile_s']:6.1f} s  "
              f"bitwise {row['bitwise_repeat']}  depth {row['depth_mm_mean']:.3f} mm  "
              f"pen {row['penetrating_mean']:.2f}  vs native {row['copy0_qpos_maxabs_vs_native']:.2e}"
              + (f"  vs jax {row['vs_jax']}" if "vs_jax" in row else ""), flush=True)
        del last, first
        bc["args"] = None  # frees the cell's device buffers
    result["errors"] = [dict(cell=list(map(str, c)), error=e) for c, e in errors.items()]
    save()
    return result


if __name__ == "__main__":
    main()
