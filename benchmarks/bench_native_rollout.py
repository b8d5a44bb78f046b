"""vicjax's rollouts against the same rollouts stepped by native MuJoCo, in one process.

    python benchmarks/bench_native_rollout.py [--task peg] [--trials 4] [--T 100] [--repeats 3] [--out FILE.json]

The baseline is what a user of the GPS reference code would write with MuJoCo's Python bindings:
the same operational-space weak-hybrid controller (with the task's gains), the same F/T reading
and the same state ``x`` (joint angles and velocities, the three tool points and
their velocities) in NumPy (float64, ``vicjax.sim.native``'s host code), stepped with
``mujoco.mj_step`` and driven from Python one trial and one control step after another. The policy is a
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

from vicjax.mdgps import init_local_controller, lg_policy_fn
from vicjax.sim import make_env
from vicjax.sim.native import NativePhysics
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
    """The rollout of :class:`vicjax.sim.MJXEnv` stepped trial by trial on the host: the torque law,
    F/T reading and state of :class:`vicjax.sim.native.NativePhysics` (NumPy, float64), driven
    from Python one control step at a time with the policy evaluated in NumPy."""

    def __init__(self, env, cond, policy: LinearGaussianPolicy):
        task = env.task
        self.env, self.m = env, task.mj_model
        self.physics = NativePhysics(env)
        self.pose = np.concatenate([task.mj_model.body_pos[task.work_body], task.mj_model.body_pos[task.held_body],
                                    task.mj_model.body_quat[task.held_body]])[None]
        state = np.zeros(self.physics.state_size)
        state[:self.m.nq] = self.m.qpos0
        state[list(task.qpos_adr)] = np.asarray(cond.q0, float)
        self.state0 = state[None]
        self.q_star = np.asarray(cond.q_star, float)[None]
        self.K, self.k = np.asarray(policy.K, float), np.asarray(policy.k, float)

    def rollout(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(x [T, dX], final tip in the goal frame [3], final tilt)`` of one trial at the mean action."""
        env, state = self.env, self.state0
        x, tip, tilt = self.physics.host_observe(self.pose, state)
        xs = []
        for t in range(env.T):
            xs.append(x[0])
            u = self.K[t] @ x[0] + self.k[t]
            state, _, _, x, tip, tilt = self.physics.host_step(self.pose, state, u[None], self.q_star)
        return np.stack(xs), tip[0], float(tilt[0])

    def physics_only(self, steps: int) -> None:
        d = mujoco.MjData(self.m)
        d.qpos[:] = self.state0[0, :self.m.nq]
        for _ in range(steps):
            mujoco.mj_step(self.m, d)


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
    tip_nat, tilt_nat = out[0][1], out[0][2]
    depth_nat, success_nat = float(-1e3 * tip_nat[2]), bool(env.success(tip_nat, tilt_nat))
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
