"""vicjax's rollouts against the same rollouts stepped by native MuJoCo, in one process.

    python benchmarks/bench_native_rollout.py [--task peg] [--trials 4] [--T 100] [--repeats 3] [--out FILE.json]

The baseline is what a user of the GPS reference code would write with MuJoCo's Python bindings:
the same operational-space weak-hybrid controller (``vicjax.control.weak_hybrid_torque``, with
the task's gains), the same F/T reading and low-pass filter and the same state ``x`` (joint
angles and velocities, the three tool points and their velocities), written in NumPy (float64)
and stepped with ``mujoco.mj_step``, one trial after another on one thread. The policy is a
time-indexed linear-Gaussian controller as the train step's rollouts use: the task's initial
controller (its preload wrench) plus a task-space PD on the tool-centre point towards its target
(``kp`` 200 N/m, ``kd`` 20 N s/m), so the action depends on the state.

Measured, at the nominal condition with the trial randomisation off and the mean action (so both
sides roll out the same trials):

- ``vicjax_s``: ``MJXEnv.rollout`` of ``--trials`` trials, jitted, after its compile (``compile_s``),
  on MJX's JAX backend; ``vicjax_native_s``: the same with ``impl="native"`` (MuJoCo's engine
  called back from the jitted rollout, ``vicjax.sim.native``);
- ``native_s``: the NumPy + ``mj_step`` loop for the same trials;
- ``native_physics_s``: ``mj_step`` alone for the same number of steps from the same start (the
  floor of any implementation on MuJoCo's C engine, one thread);
- agreement: the largest difference of the state ``x`` per control step (``x_maxabs_per_step``;
  ``x_maxabs_before_contact``: up to the first control step with a penetrating contact, where
  float32 MJX and float64 MuJoCo follow the same smooth dynamics; in contact MJX's collision
  and solver differ from MuJoCo's, so the two part from there), and each side's final tip depth
  and success.

With ``--task`` of a different scene the same holds (``opspace`` controller, no scripted search).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import vicjax  # noqa: F401  (XLA flags first)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vicjax import control as ctl
from vicjax.mdgps import init_local_controller, lg_policy_fn
from vicjax.sim import make_env
from vicjax.sim.env import GRAVITY, POINT_OFFSET
from vicjax.types import LinearGaussianPolicy

KP, KD = 200.0, 20.0  # the policy's task-space PD (N/m, N s/m)


def pd_policy(env, cond) -> LinearGaussianPolicy:
    """The initial controller of ``cond`` plus a task-space PD on the tool-centre point (module docstring)."""
    lg = init_local_controller(env, cond, env.T, init_var=1.0)
    K, k = np.array(lg.K), np.array(lg.k)
    p0 = np.asarray(cond.points_target[:3])
    K[:, :3, 14:17] -= KP * np.eye(3)
    K[:, :3, 23:26] -= KD * np.eye(3)
    k[:, :3] += KP * p0
    return lg._replace(K=jnp.asarray(K, jnp.float32), k=jnp.asarray(k, jnp.float32))


class NativeRollout:
    """The rollout of :class:`vicjax.sim.MJXEnv` written with MuJoCo's Python bindings (float64)."""

    def __init__(self, env, cond, policy: LinearGaussianPolicy):
        task = env.task
        self.env, self.m = env, task.mj_model
        assert self.m.nu == 7, "the arm's 7 actuators are the model's controls"
        self.qa, self.da = np.asarray(task.qpos_adr), np.asarray(task.dof_adr)
        self.tcp, self.body = task.tcp_site, int(self.m.site_bodyid[task.tcp_site])
        self.q0, self.q_star = np.asarray(cond.q0, float), np.asarray(cond.q_star, float)
        self.K, self.k = np.asarray(policy.K, float), np.asarray(policy.k, float)
        g = env.gains
        self.kp, self.kd = np.asarray(g.kp), np.asarray(g.kd)
        self.s1, self.s2, self.kn = np.asarray(g.s1), np.asarray(g.s2), np.asarray(g.kn)
        self.task_kp, self.damping = (np.asarray(g.task_kp) if g.task_kp else None), g.damping
        self.lim = np.asarray(task.torque_limit)
        self.ft_adr, self.ft_site, self.ft_body = task.ft_adr, task.ft_site, task.ft_body
        self.mg = self.m.body_subtreemass[self.ft_body] * GRAVITY
        self.alpha = env.dt_control / (env.ft_filter_tau + env.dt_control)
        self.jp, self.jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))

    def start(self) -> mujoco.MjData:
        d = mujoco.MjData(self.m)
        d.qpos[self.qa] = self.q0
        mujoco.mj_kinematics(self.m, d)
        mujoco.mj_comPos(self.m, d)
        return d

    def _jac(self, d, point):
        mujoco.mj_jac(self.m, d, self.jp, self.jr, point, self.body)
        return self.jp[:, self.da], self.jr[:, self.da]

    def observe(self, d) -> np.ndarray:
        q, qd = d.qpos[self.qa], d.qvel[self.da]
        p0, R = d.site_xpos[self.tcp].copy(), d.site_xmat[self.tcp].reshape(3, 3)
        pts = [p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]]
        vel = [self._jac(d, p)[0] @ qd for p in pts]
        return np.concatenate([q, qd, *pts, *vel])

    def command(self, d, u) -> np.ndarray:
        q, qd = d.qpos[self.qa], d.qvel[self.da]
        jp, jr = self._jac(d, d.site_xpos[self.tcp])
        J = np.concatenate([jp, jr])
        dq = q - self.q_star
        stiff = J.T @ (self.task_kp * (J @ dq)) if self.task_kp is not None else self.kp * dq
        tau = self.s1 * (-stiff - self.kd * qd) + self.s2 * (J.T @ u)
        if self.kn.any():
            proj = np.eye(7) - J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), J)
            tau = tau + proj @ (-self.kn * dq)
        return np.clip(tau, -self.lim, self.lim)

    def ft_reading(self, d) -> np.ndarray:
        raw = d.sensordata[self.ft_adr: self.ft_adr + 6]
        R = d.site_xmat[self.ft_site].reshape(3, 3)
        lever = d.subtree_com[self.ft_body] - d.site_xpos[self.ft_site]
        return np.concatenate([raw[:3] + R.T @ self.mg, raw[3:] + R.T @ np.cross(lever, self.mg)])

    def rollout(self) -> tuple[np.ndarray, mujoco.MjData]:
        """``(x [T, dX], final data)`` of one trial at the mean action."""
        env, d, ft = self.env, self.start(), np.zeros(6)
        xs = []
        for t in range(env.T):
            x = self.observe(d)
            xs.append(x)
            u = self.K[t] @ x + self.k[t]
            ft_sum = np.zeros(6)
            for _ in range(env.n_substeps):
                d.ctrl[:] = self.command(d, u)
                mujoco.mj_step(self.m, d)
                ft_sum += self.ft_reading(d)
            mujoco.mj_kinematics(self.m, d)
            mujoco.mj_comPos(self.m, d)
            ft = ft + self.alpha * (ft_sum / env.n_substeps - ft)
        return np.stack(xs), d

    def physics_only(self, steps: int) -> None:
        d = self.start()
        for _ in range(steps):
            mujoco.mj_step(self.m, d)


def tip_and_success(env, d) -> tuple[float, bool]:
    """Final tip depth below the goal entrance (mm) and the task's success test, of native data ``d``."""
    task, spec = env.task, env.task.spec
    gp, gR = d.site_xpos[task.goal_site], d.site_xmat[task.goal_site].reshape(3, 3)
    tip = gR.T @ (d.site_xpos[task.part_tip_site] - gp)
    cos = np.clip(-d.xmat[task.held_body].reshape(3, 3)[:, 2] @ gR[:, 2], -1.0, 1.0)
    ok = (-tip[2] >= spec.success_depth) & (np.linalg.norm(tip[:2]) <= spec.success_lateral) \
        & (np.degrees(np.arccos(cos)) <= spec.success_tilt_deg)
    return float(-1e3 * tip[2]), bool(ok)


def measure(task: str, trials: int, T: int, repeats: int) -> dict:
    env = make_env(task, T=T, impl="jax")
    cond = env.default_condition()
    policy = pd_policy(env, cond)
    var = env.nominal_variation()
    f = jax.jit(lambda k: env.rollout_info(lg_policy_fn, policy, k, trials, cond, 0.0, var))
    t0 = time.perf_counter()
    samples, info = jax.block_until_ready(f(jax.random.key(0)))
    compile_s = time.perf_counter() - t0
    vj = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(jax.random.key(0)))
        vj.append(time.perf_counter() - t0)

    env_n = make_env(task, T=T, impl="native")
    fn = jax.jit(lambda k: env_n.rollout_info(lg_policy_fn, policy, k, trials, cond, 0.0, var))
    jax.block_until_ready(fn(jax.random.key(0)))
    vn = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(jax.random.key(0)))
        vn.append(time.perf_counter() - t0)

    nat = NativeRollout(env, cond, policy)
    nt, npt = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = [nat.rollout() for _ in range(trials)]
        nt.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(trials):
            nat.physics_only(T * env.n_substeps)
        npt.append(time.perf_counter() - t0)
    x_nat = out[0][0]
    x_vj = np.asarray(samples.x[0], float)
    err = np.abs(x_vj - x_nat).max(axis=1)
    depth_vj = float(-1e3 * np.asarray(info.tip_local)[0, -1, 2])
    depth_nat, success_nat = tip_and_success(env, out[0][1])
    md = np.asarray(info.min_dist)[0]
    first_contact = int(np.argmax(md < 0)) if (md < 0).any() else T  # first control step with a penetrating contact
    steps = trials * T * env.n_substeps
    return dict(task=task, trials=trials, T=T, n_substeps=env.n_substeps, physics_steps=steps,
                compile_s=compile_s, vicjax_s=min(vj), vicjax_times_s=vj, vicjax_native_s=min(vn),
                native_s=min(nt), native_times_s=nt, native_physics_s=min(npt),
                vicjax_steps_per_s=steps / min(vj), native_steps_per_s=steps / min(nt),
                native_physics_steps_per_s=steps / min(npt),
                x_maxabs_per_step=err.tolist(), first_contact_step=first_contact,
                x_maxabs_before_contact=float(err[:first_contact + 1].max()), x_maxabs=float(err.max()),
                vicjax_success=bool(np.asarray(samples.success)[0]), vicjax_final_depth_mm=depth_vj,
                native_success=success_nat, native_final_depth_mm=depth_nat)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="peg", help="an MJX task (default: %(default)s)")
    ap.add_argument("--trials", type=int, default=4, help="trials per rollout (default: %(default)s, the paper's)")
    ap.add_argument("--T", type=int, default=100, help="control steps (default: %(default)s, the paper's)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats, the best reported (default: %(default)s)")
    ap.add_argument("--out", help="write the results JSON here")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.T < 1 or args.repeats < 1:
        ap.error("--trials, --T and --repeats must be positive")
    row = measure(args.task, args.trials, args.T, args.repeats)
    dev = jax.devices()[0]
    res = dict(benchmark="bench_native_rollout", device=dev.device_kind, platform=dev.platform, jax=jax.__version__,
               mujoco=mujoco.__version__, python=platform.python_version(), cpu_count=os.cpu_count(), results=[row])
    print(f"{row['task']}: {row['trials']} trials x {row['T']} control steps x {row['n_substeps']} physics steps on "
          f"{dev.device_kind}: vicjax {row['vicjax_s']:.3f} s (compile {row['compile_s']:.0f} s), with impl='native' "
          f"{row['vicjax_native_s']:.3f} s, native MuJoCo + NumPy "
          f"{row['native_s']:.3f} s, mj_step alone {row['native_physics_s']:.3f} s; state difference "
          f"{row['x_maxabs_before_contact']:.1e} until the first contact (control step {row['first_contact_step']}), "
          f"{row['x_maxabs']:.1e} over all; final depth "
          f"{row['vicjax_final_depth_mm']:.2f} / {row['native_final_depth_mm']:.2f} mm, inserted "
          f"{row['vicjax_success']} / {row['native_success']}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    main()
