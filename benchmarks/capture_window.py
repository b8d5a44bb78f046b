"""What limits an insertion: each trial's start error against its outcome (capture windows).

A controller that aims at the condition's target pose ``q*`` lands the part off the true goal by the
trial's goal and grasp errors, and (``square``, ``mesh``) meets the work piece at its start angle. For
``--trials`` mean-action trials of one policy this benchmark records per trial

- ``aim_lateral_mm``: how far off the true goal axis ``q*`` puts the part's tip under the trial's errors
  (:meth:`vicjax.sim.MJXEnv.aim_error`): what the lead-in (edge break, chamfer) has to capture;
- ``work_angle_deg``: the work-piece hinge's start angle off the reset protocol's centre (the angle at
  which the parts were assembled), and ``aim_yaw_deg``, the part's turn about the goal axis from the
  grasp error;
- the outcome: success, the final depth, and where the part stopped: ``seated`` (success), ``top``
  (less than 1 mm deep: on the goal's top face or the shaft's top), ``partway`` (between; the depth
  quantiles say where: ``mesh``'s teeth meet 12 mm down);

and bins the success rate (95% Wilson intervals) against ``aim_lateral_mm`` and ``work_angle_deg``.
For the scenes with a work-piece hinge it also scans the hinge's angle with the part seated at ``q*``
(native MuJoCo, ``mj_geomDistance`` between the part's and the work piece's geoms): the angles at
which the seated parts do not overlap, the geometric window the reset has to leave or the policy
has to find.

The policy: ``--run DIR`` (a ``vicjax-train`` run directory; ``--policy lg``, the local controller
of condition 0, or ``nn``; its first seed), or, without ``--run``, the task's initial local
controller (the weak position loop and the contact preload alone: ``vicjax.sim.MJXEnv.init_controller``),
optionally with :class:`vicjax.sim.TaskSpec` fields overridden (``--spec``).

    python benchmarks/capture_window.py --task mesh --trials 200 --out capture_mesh_init.json
    python benchmarks/capture_window.py --task peg --trials 100 \
        --spec '{"loop_task_kp": [3000, 3000, 316, 100, 100, 10.8]}'     # the same with a softer tilt
    vicjax-train --task mesh --policy lg --action-weight 1e-4 --out runs/mesh
    python benchmarks/capture_window.py --run runs/mesh --policy lg --trials 200 --out capture_mesh.json
    python benchmarks/capture_window.py --teeth 2.4:22 2.0:21.5     # mesh's seated window for other box teeth

``--teeth`` runs no trials: it scans the seated window of ``mesh`` with both gears' box teeth
resized (:func:`tooth_windows`).

The stored figures (``benchmarks/results/capture_window_*.json``) and their machine are in
``benchmarks/README.md``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import mujoco
import numpy as np

from vicjax import cli, rundir, stats
from vicjax.config import PROTOCOLS, to_jsonable
from vicjax.experiments import machine
from vicjax.sim import load_task, make_env

#: Upper edges (mm) of the ``aim_lateral_mm`` bins.
LATERAL_EDGES_MM = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, float("inf"))
#: Width (deg) of the ``work_angle_deg`` bins.
ANGLE_BIN_DEG = 1.0
#: Below this depth (m) a part that did not succeed stopped on the top face.
TOP_DEPTH = 0.001


def load_policy(run_dir: Path, which: str):
    """``(env, policy_fn, params, cond, description, config)`` of a run's first seed."""
    run, job, state, step = cli.load_run(run_dir)
    config = run.read_config()
    if not hasattr(job.env, "aim_error"):
        raise ValueError(f"{run_dir}: task {config['task']!r} has no physics scene (the linear test system)")
    if config["seeds"] > 1:
        state = jax.tree.map(lambda x: x[0], state)
    if which == "nn" and not job.has_network:
        raise ValueError(f"{run_dir} trained no network; use --policy lg")
    policy_fn, params = job.policy(state, which)
    cond = job.eval_condition(state, np.zeros(3))
    params = job.retarget(params, cond)  # a goal-relative controller bound to the goal (a no-op otherwise)
    what = (f"{config['task']}, {config['method']}: the {'iLQG controller' if which == 'lg' else 'network'} of a "
            f"vicjax-train run (--policy {config['policy']}, {step} iterations, seed {config['seed']})")
    return job.env, policy_fn, params, cond, what, config


def initial_policy(task: str, protocol: str, spec: dict | None = None):
    """``(env, policy_fn, params, cond, description, None)`` of the task's initial local controller,
    with ``spec``'s :class:`vicjax.sim.TaskSpec` fields overridden (e.g. the weak loop's ``loop_task_kp``)."""
    spec = {k: tuple(v) if isinstance(v, list) else v for k, v in (spec or {}).items()}
    env = make_env(load_task(task, **spec), impl="jax", protocol=protocol)
    cond = env.default_condition()
    _, u0 = env.init_controller(cond)
    what = f"{task}: the initial local controller (the constant wrench {np.asarray(u0).round(3).tolist()})" + (
        f", task spec {spec}" if spec else "")
    return env, (lambda p, x, ft, t, eps: p), u0, cond, what, None


def trials(env, policy_fn, params, cond, n: int, seed: int) -> dict:
    """Per-trial start errors and outcomes of ``n`` mean-action trials (arrays ``[n]``)."""
    key = jax.random.key(seed)
    keys = jax.random.split(key, n)

    @jax.jit
    def go(p, key, keys):
        samples, info = env.rollout_info(policy_fn, p, key, n, cond, noise_scale=0.0)
        tip, yaw, work = jax.vmap(lambda k: env.aim_error(k, cond))(keys)
        return samples.success, info.tip_local[:, -1], tip, yaw, work

    succ, tip_end, tip_aim, yaw, work = map(np.asarray, go(params, key, keys))
    s = env.default_variation()
    centre = float(s.work_angle_center_deg) if work.shape[1] else 0.0
    depth = -tip_end[:, 2]
    where = np.where(succ, "seated", np.where(depth < TOP_DEPTH, "top", "partway"))
    return dict(success=succ.astype(bool), depth_mm=1e3 * depth, final_lateral_mm=1e3 * np.hypot(*tip_end[:, :2].T),
                aim_lateral_mm=1e3 * np.hypot(*tip_aim[:, :2].T), aim_yaw_deg=yaw,
                work_angle_deg=(work[:, 0] - centre) if work.shape[1] else None, stopped=where)


def binned(values: np.ndarray, success: np.ndarray, edges, start: float = 0.0) -> list[dict]:
    """Success per bin ``(lo, hi]`` of ``values``, the first from ``start`` (included), the bins'
    upper edges ``edges``, with Wilson intervals; empty bins left out."""
    rows, lo = [], start
    for hi in edges:
        m = ((values > lo) | ((values == lo) & (lo == start))) & (values <= hi)
        if m.any():
            k, n = int(success[m].sum()), int(m.sum())
            rows.append(dict(lo=lo, hi=hi, successes=k, trials=n, rate=k / n, ci95=list(stats.proportion_ci(k, n))))
        lo = hi
    return rows


def seated_clearance(env, angles_deg: np.ndarray, model: mujoco.MjModel | None = None) -> list[dict]:
    """The smallest distance (mm; negative: overlap) over the scene's contact pairs between the held
    part and the work piece (the hinge's body and its children) of ``env``'s task (an ``MJXEnv``), with
    the part seated at ``q*`` and the hinge turned by each of ``angles_deg`` off the reset protocol's
    centre (``env.default_variation().work_angle_center_deg``: where the parts were assembled under
    the paper protocol), each row's ``angle_deg`` that offset (native MuJoCo; ``[]`` without a
    hinge). ``model``: a copy of the task's model with other geom sizes (:func:`tooth_windows`;
    default the task's own)."""
    t = env.task
    if not t.work_qpos_adr:
        return []
    m = t.mj_model if model is None else model
    d = mujoco.MjData(m)
    jnt = int(np.flatnonzero(m.jnt_qposadr == t.work_qpos_adr[0])[0])
    hinge_body = int(m.jnt_bodyid[jnt])

    def under(body, root):
        while body != 0:
            if body == root:
                return True
            body = int(m.body_parentid[body])
        return False

    # the scene's explicit contact pairs between the held part and the work piece
    pairs = [(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2)
             if (under(int(m.geom_bodyid[a]), t.held_body) and under(int(m.geom_bodyid[b]), hinge_body))
             or (under(int(m.geom_bodyid[b]), t.held_body) and under(int(m.geom_bodyid[a]), hinge_body))]
    q_star = np.asarray(env.default_condition().q_star, np.float64)
    centre = float(env.default_variation().work_angle_center_deg)
    rows = []
    for a in angles_deg:
        d.qpos[:] = m.qpos0
        d.qpos[list(t.qpos_adr)] = q_star
        d.qpos[t.work_qpos_adr[0]] += np.deg2rad(centre + a)
        mujoco.mj_forward(m, d)
        dist = min(mujoco.mj_geomDistance(m, d, g1, g2, 0.01, None) for g1, g2 in pairs)
        rows.append(dict(angle_deg=float(a), min_distance_mm=1e3 * dist))
    return rows


def tooth_windows(env, sizes_mm, angles_deg: np.ndarray) -> list[dict]:
    """``mesh``'s seated window for other box teeth: for each ``(thickness, tip radius)`` in mm, both
    gears' teeth made that thick (tangentially) and that long (the root radius kept), the
    :func:`seated_clearance` scan over ``angles_deg`` (off the protocol's centre, the mesh angle) in a
    copy of the model, and its :func:`_window`. The task's model is not changed.

    Returns:
      one dict per size: ``thickness_mm``, ``tip_mm``, ``window_deg`` (``None``: no clear angle),
      ``best_clearance_mm``.

    Raises:
      ValueError: the task has no gear teeth (geoms ``tooth*`` / ``mtooth*``), or a size is not a
        positive thickness with its tip beyond the root.
    """
    m0 = env.task.mj_model
    names = [mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m0.ngeom)]
    teeth = [i for i, n in enumerate(names)
             if n.startswith(("tooth", "mtooth")) and m0.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX]
    if not teeth:
        raise ValueError(f"task {env.task.spec.name!r} has no box gear teeth (geoms tooth* / mtooth*): use --task mesh")
    radius = np.linalg.norm(m0.geom_pos[teeth, :2], axis=1)  # each tooth's centre from its gear's axis
    root = radius - m0.geom_size[teeth, 0]                     # the box's radial half-length is size[0]
    rows = []
    for thickness, tip in sizes_mm:
        if not (thickness > 0 and tip * 1e-3 > root.max()):
            raise ValueError(f"tooth size {thickness}:{tip} mm: the thickness must be > 0 and the tip radius beyond "
                             f"the root ({1e3 * root.max():.2f} mm)")
        m = copy.deepcopy(m0)
        half = (tip * 1e-3 - root) / 2
        m.geom_size[teeth, 0] = half
        m.geom_size[teeth, 1] = thickness * 1e-3 / 2
        m.geom_pos[teeth, :2] = m0.geom_pos[teeth, :2] * ((root + half) / radius)[:, None]
        scan = seated_clearance(env, angles_deg, m)
        rows.append(dict(thickness_mm=float(thickness), tip_mm=float(tip), window_deg=_window(scan),
                         best_clearance_mm=round(max(r["min_distance_mm"] for r in scan), 3)))
    return rows


def _window(rows: list[dict]) -> list[float] | None:
    """``[lo, hi]`` (deg) of the contiguous no-overlap range around the scan's clearest angle, its
    edges interpolated linearly between scan points; ``None`` when every angle overlaps."""
    a = np.array([r["angle_deg"] for r in rows])
    c = np.array([r["min_distance_mm"] for r in rows])
    i = int(np.argmax(c))
    if c[i] < 0:
        return None
    lo, hi = i, i
    while lo > 0 and c[lo - 1] >= 0:
        lo -= 1
    while hi < len(c) - 1 and c[hi + 1] >= 0:
        hi += 1
    edge = lambda j, k: float(a[j] + (a[k] - a[j]) * c[j] / (c[j] - c[k]))  # noqa: E731  zero between j and k
    return [round(edge(lo, lo - 1) if lo > 0 else float(a[0]), 3), round(edge(hi, hi + 1) if hi < len(c) - 1 else float(a[-1]), 3)]


def _tooth_size(text: str) -> tuple[float, float]:
    """``THICKNESS:TIP`` (mm) of ``--teeth``."""
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a tooth size is THICKNESS:TIP in mm, e.g. 2.0:21.5; got {text!r}") from None
    return a, b


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="mesh", choices=("peg", "gear", "square", "mesh"), help="task of the initial controller (ignored with --run)")
    ap.add_argument("--run", type=Path, help="a vicjax-train run directory (default: the initial controller)")
    ap.add_argument("--policy", choices=("lg", "nn"), default="lg", help="with --run: which controller (default lg)")
    ap.add_argument("--protocol", choices=PROTOCOLS, help="reset protocol (default: the run's; without --run paper)")
    ap.add_argument("--spec", type=json.loads, default={},
                    help="without --run: TaskSpec fields to override, as JSON, e.g. "
                         "'{\"loop_task_kp\": [3000, 3000, 316, 100, 100, 10.8]}' (a softer tilt)")
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1000, help="PRNG seed of the trials")
    ap.add_argument("--out", type=Path, help="write the JSON here")
    ap.add_argument("--teeth", nargs="+", type=_tooth_size, metavar="THICKNESS:TIP",
                    help="instead of trials: mesh's seated window for box teeth of these sizes in mm, e.g. 2.4:22 "
                         "(the scene's own) 2.0:21.5 (tooth_windows)")
    args = ap.parse_args(argv)
    if args.teeth:
        if args.run is not None or args.spec:
            ap.error("--teeth scans the scene's geometry alone: leave out --run and --spec")
        env = make_env(args.task, T=1, protocol=args.protocol or "paper")
        try:
            rows = tooth_windows(env, args.teeth, np.arange(-4.0, 4.0001, 0.02))
        except ValueError as e:
            ap.error(str(e))
        out = dict(task=args.task, protocol=env.protocol, teeth=rows, machine=machine())
        print("tooth thickness:tip (mm)   seated window off the mesh angle (deg)   best clearance (mm)")
        for r in rows:
            print(f"  {r['thickness_mm']:.2f}:{r['tip_mm']:.2f}   {r['window_deg']}   {r['best_clearance_mm']:.3f}")
        if args.out:
            rundir.write_json_atomic(args.out, to_jsonable(out), sort_keys=False)
        return out
    if args.trials < 1:
        ap.error(f"--trials must be >= 1, got {args.trials}")
    if args.spec and args.run is not None:
        ap.error("--spec changes the initial controller's task; a --run keeps the task it was trained on")
    if args.run is not None:
        try:
            env, policy_fn, params, cond, what, config = load_policy(args.run, args.policy)
        except (ValueError, rundir.RunError) as e:
            ap.error(str(e))
        if args.protocol is not None and args.protocol != env.protocol:
            env = dataclasses.replace(env, protocol=args.protocol)
    else:
        try:
            env, policy_fn, params, cond, what, config = initial_policy(args.task, args.protocol or "paper", args.spec)
        except (TypeError, ValueError) as e:
            ap.error(f"--spec: {e}")
    t0 = time.perf_counter()
    tr = trials(env, policy_fn, params, cond, args.trials, args.seed)
    wall = time.perf_counter() - t0
    succ = tr["success"]
    k, n = int(succ.sum()), len(succ)
    stopped = {w: int((tr["stopped"] == w).sum()) for w in ("seated", "top", "partway")}
    partway = tr["depth_mm"][tr["stopped"] == "partway"]
    out = dict(
        policy=what, run_config=config, task=env.task.spec.name, protocol=env.protocol, trials=n, seed=args.seed,
        success=dict(successes=k, trials=n, rate=k / n, ci95=list(stats.proportion_ci(k, n))),
        stopped=stopped,
        partway_depth_mm_quantiles=(np.quantile(partway, [0.1, 0.5, 0.9]).round(2).tolist() if partway.size else None),
        by_aim_lateral_mm=binned(tr["aim_lateral_mm"], succ, LATERAL_EDGES_MM),
        top_stops_aim_lateral_mm_min=(float(tr["aim_lateral_mm"][tr["stopped"] == "top"].min()) if stopped["top"] else None),
        seated_aim_lateral_mm_max=(float(tr["aim_lateral_mm"][succ].max()) if k else None),
        wall_s=wall, machine=machine(),
    )
    if tr["work_angle_deg"] is not None:
        a = tr["work_angle_deg"]
        lim = float(np.ceil(np.abs(a).max() / ANGLE_BIN_DEG)) * ANGLE_BIN_DEG
        edges = tuple(np.arange(-lim + ANGLE_BIN_DEG, lim + 1e-9, ANGLE_BIN_DEG))
        out["by_work_angle_deg"] = binned(a, succ, edges, start=-lim)
        scan = seated_clearance(env, np.round(np.arange(-3.0, 3.001, 0.05), 3))  # off the centre, as work_angle_deg
        out["seated_clearance"] = scan
        out["seated_window_deg"] = _window(scan)
    out["per_trial"] = {k2: np.asarray(v).tolist() for k2, v in tr.items() if v is not None}
    print(report(out))
    if args.out:
        rundir.write_json_atomic(args.out, to_jsonable(out), sort_keys=False)
    return out


def report(out: dict) -> str:
    """A plain-text summary of :func:`main`'s result."""
    s = out["success"]
    lines = [f"{out['policy']}, protocol {out['protocol']}: {s['successes']}/{s['trials']} seated "
             f"[{100 * s['ci95'][0]:.0f}, {100 * s['ci95'][1]:.0f}]%; stopped {out['stopped']}, "
             f"partway depth quantiles (10/50/90%) {out['partway_depth_mm_quantiles']} mm"]
    lines.append("aim lateral (mm)   seated / trials")
    for r in out["by_aim_lateral_mm"]:
        lines.append(f"  ({r['lo']:.2f}, {r['hi']:.2f}]   {r['successes']:3d} / {r['trials']:3d}  {100 * r['rate']:5.1f}%")
    if "by_work_angle_deg" in out:
        lines.append("work angle off the protocol's centre (deg)   seated / trials")
        for r in out["by_work_angle_deg"]:
            lines.append(f"  ({r['lo']:+.1f}, {r['hi']:+.1f}]   {r['successes']:3d} / {r['trials']:3d}  {100 * r['rate']:5.1f}%")
        lines.append(f"seated at q*, no overlap for work angles {out['seated_window_deg']} deg off the centre")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
