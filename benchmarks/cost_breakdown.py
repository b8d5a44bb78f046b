"""Where a trained run's cost comes from, checkpoint by checkpoint (a diagnosis tool).

For each chosen checkpoint of a ``vicjax-train`` run (one seed), roll out the
local controllers of the chosen training conditions and split every sample's total cost
into the running point cost (steps ``0 .. T-2``), the final step's point cost and the action
penalty ``1/2 w_u |u|^2``, next to whether the trial succeeded and, on the MuJoCo tasks, where
the part ended (depth, lateral offset, tilt)::

    vicjax-train --task gear --conditions 5 --keep 10 --out runs/g5
    python benchmarks/cost_breakdown.py runs/g5 --steps 5 7 --conditions 0 3 --out g5_costs.json

Checkpoint ``k`` holds the state after ``k`` iterations, so its local controllers are the
ones that drew iteration ``k``'s samples: e.g. a collapse of a five-condition ``gear`` run
traced to the action penalty.

With ``--controllers`` nothing is rolled out: each checkpoint's local controllers are
summarised instead (the C-step's eta and step multiplier; the feedback gains' Frobenius
norm ``|K_t|`` and the exploration std ``sqrt(diag cov_t)``, median and max over ``t``; the
network head's std; the largest ``|u|`` per action in the dynamics buffer, i.e. in the
rollouts drawn so far): e.g. runaway samples of the default job at ``--action-weight 1e-4``
traced to the C-step that raised the gains tenfold before them::

    python benchmarks/cost_breakdown.py runs/aw4 --controllers --out aw4_gains.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="cost_breakdown.py", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run", type=Path, help="a vicjax-train run directory (one seed, an MJX task)")
    p.add_argument("--steps", type=int, nargs="+", default=None, help="checkpoints (default: all on disk)")
    p.add_argument("--conditions", type=int, nargs="+", default=[0], help="training conditions to roll out")
    p.add_argument("--samples", type=int, default=4, help="rollouts per condition and noise setting")
    p.add_argument("--noise", type=float, nargs="+", default=[1.0, 0.0],
                   help="exploration noise scales (1 = the controller's own, 0 = mean action)")
    p.add_argument("--seed", type=int, default=11, help="PRNG seed of the rollouts")
    p.add_argument("--controllers", action="store_true",
                   help="summarise each checkpoint's local controllers (gains, exploration std, eta, buffer actions) "
                        "instead of rolling them out")
    p.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    return p.parse_args(argv)


def breakdown(job, state, condition: int, samples: int, noise: float, key):
    """Cost split and end state of ``samples`` rollouts of condition ``condition``'s local controller.

    Returns:
      dict of per-sample lists: ``total``, ``running_point``, ``final_point``, ``action`` (cost),
      ``success`` and, for envs with ``rollout_info`` (the MuJoCo tasks; else ``None``),
      ``depth_mm``, ``lateral_mm``, ``tilt_deg``.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vicjax.cost import make_target_cost
    from vicjax.mdgps import action_refs, lg_policy_fn

    env, cfg = job.env, job.mdgps_config
    T = env.T
    step_cost = make_target_cost(cfg.cost, env.point_index, env.dX, T)
    lg = jax.tree.map(lambda a: a[condition], state.local)
    cond = jax.tree.map(lambda a: a[condition], state.conditions)
    u_ref = action_refs(cfg.cost, env, state.conditions)[condition]

    has_info = hasattr(env, "rollout_info")
    target_x = env.target_x_for if hasattr(env, "target_x_for") else (lambda c: jnp.asarray(env.target_x))

    @jax.jit
    def run(lg, cond, key):
        if has_info:
            s, info = env.rollout_info(lg_policy_fn, lg, key, samples, cond, noise_scale=noise)
            end = (info.tip_local[:, -1], info.tilt_deg[:, -1])
        else:
            s, end = env.rollout(lg_policy_fn, lg, key, samples, cond, noise_scale=noise), None
        tx = target_x(cond).astype(s.x.dtype)
        ref = u_ref.astype(s.u.dtype)
        c = jax.vmap(lambda x, uu: jax.vmap(lambda xx, u1, t: step_cost(xx, u1, t, tx, ref))(x, uu, jnp.arange(T)))(s.x, s.u)
        act = 0.5 * cfg.cost.action_weight * jnp.sum((s.u - ref) ** 2, -1)
        return s.success, end, c, act

    success, end, c, act = run(lg, cond, key)
    c, act = np.asarray(c, np.float64), np.asarray(act, np.float64)
    point = c - act
    out = {"total": c.sum(1).tolist(), "running_point": point[:, :-1].sum(1).tolist(),
           "final_point": point[:, -1].tolist(), "action": act.sum(1).tolist(),
           "success": np.asarray(success).astype(bool).tolist(), "depth_mm": None, "lateral_mm": None, "tilt_deg": None}
    if end is not None:
        tip, tilt = np.asarray(end[0], np.float64), np.asarray(end[1], np.float64)
        out.update(depth_mm=(-tip[:, 2] * 1e3).tolist(), lateral_mm=(np.linalg.norm(tip[:, :2], axis=-1) * 1e3).tolist(),
                   tilt_deg=tilt.tolist())
    return out


def controller_stats(state, condition: int) -> dict:
    """Summary of condition ``condition``'s local controller in a (one-seed) train state.

    Returns:
      dict: ``eta``, ``step_mult`` (floats); ``gain_norm_median`` / ``gain_norm_max``
      (Frobenius norm of ``K_t [dU, dX]`` over ``t``); ``action_std_median`` /
      ``action_std_max`` (``[dU]``, of ``sqrt(diag cov_t)`` over ``t``); ``network_std``
      (``[dU]`` or ``None`` without a network); ``buffer_abs_u_max`` (``[dU]``, over the
      rollouts in the dynamics buffer; zeros before the first iteration).
    """
    import numpy as np

    pick = lambda a: np.asarray(a, np.float64)[condition]  # noqa: E731
    K, cov = pick(state.local.K), pick(state.local.cov)
    gains = np.linalg.norm(K, axis=(1, 2))
    std = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
    u = pick(state.buffer.u)  # [capacity, T, dU]; rows 0 .. count-1 hold rollouts
    u = u[: int(pick(state.buffer.count))]
    if u.shape[0] == 0:
        u = np.zeros((1,) + u.shape[1:])
    net_std = None if state.policy is None else np.sqrt(np.asarray(state.policy.var, np.float64)).reshape(-1).tolist()
    return {"eta": float(pick(state.eta)), "step_mult": float(pick(state.step_mult)),
            "gain_norm_median": float(np.median(gains)), "gain_norm_max": float(gains.max()),
            "action_std_median": np.median(std, 0).tolist(), "action_std_max": std.max(0).tolist(),
            "network_std": net_std, "buffer_abs_u_max": np.abs(u).reshape(-1, u.shape[-1]).max(0).tolist()}


def main(argv=None) -> list[dict]:
    args = parse(argv)
    import jax
    import numpy as np

    from vicjax import jobs, rundir

    try:
        run = rundir.RunDir(args.run)
        config = run.read_config()
        if config.get("seeds", 1) > 1:
            raise ValueError(f"{args.run} trained {config['seeds']} seeds at once; this tool reads one-seed runs")
        job = jobs.job_from_config(config)
        if job.step is None:
            raise ValueError(f"{args.run} is a {config['method']} run: nothing was learned, no local controllers")
        M = int(config["conditions"])
        bad = [m for m in args.conditions if not 0 <= m < M]
        if bad:
            raise ValueError(f"--conditions {bad}: the run trained conditions 0..{M - 1}")
        ckpt = rundir.Checkpointer(run.checkpoint_path, keep=10**6)
        on_disk = ckpt.steps()
        steps = args.steps or on_disk
        missing = [s for s in steps if s not in on_disk]
        if missing:
            raise ValueError(f"no checkpoint {missing} in {run.checkpoint_path} (on disk: {on_disk}; "
                             "vicjax-train --keep N keeps the last N)")
    except (ValueError, rundir.RunError) as e:
        sys.exit(f"cost_breakdown.py: error: {e}")
    template = jax.eval_shape(job.init, jax.random.key(0))
    rows = []
    try:
        for step in steps:
            state, _ = ckpt.restore(template, step)
            for m in args.conditions:
                if args.controllers:
                    r = controller_stats(state, m)
                    rows.append({"checkpoint": step, "condition": m, **r})
                    f = lambda v: np.round(np.asarray(v, np.float64), 3).tolist()  # noqa: E731
                    print(f"checkpoint {step} condition {m}: eta {r['eta']:.3g}, step mult {r['step_mult']:.3g}, "
                          f"|K| median {r['gain_norm_median']:.3g} max {r['gain_norm_max']:.3g}\n  action std median "
                          f"{f(r['action_std_median'])}, max {f(r['action_std_max'])}\n  buffer max |u| "
                          f"{f(r['buffer_abs_u_max'])}", flush=True)
                    continue
                for ns in args.noise:
                    r = breakdown(job, state, m, args.samples, ns, jax.random.key(args.seed))
                    rows.append({"checkpoint": step, "condition": m, "noise": ns, **r})
                    f = lambda k, d=3: np.round(r[k], d).tolist()  # noqa: E731
                    end = ("" if r["depth_mm"] is None else f"\n  end: depth mm {f('depth_mm', 1)}, lateral mm "
                           f"{f('lateral_mm', 2)}, tilt deg {f('tilt_deg', 2)}")
                    print(f"checkpoint {step} condition {m} noise {ns:g}: success {np.asarray(r['success'], int).tolist()}"
                          f"\n  cost total {f('total')} = running point {f('running_point')} + final point "
                          f"{f('final_point')} + action {f('action')}" + end, flush=True)
    finally:
        ckpt.close()
    if args.out is not None:
        args.out.write_text(json.dumps({"run": str(args.run), "config": config, "rows": rows}, indent=1))
        print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
