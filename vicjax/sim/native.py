"""Native MuJoCo physics for the rollouts of :class:`vicjax.sim.env.MJXEnv` (``impl="native"``).

The rollout stays one jitted JAX program: the policy, the scripted search, the F/T filter and
noise, the trial randomisation and everything after the rollout are unchanged. Only what happens
inside a control step (``n_substeps`` physics steps with the controller's torque law evaluated at
each, the F/T reading averaged over them, the state ``x`` and the tip in the goal frame at the
end) runs on the host, in MuJoCo's C engine (float64) through one ``jax.pure_callback`` per
control step for all the trials of the program at once. The torque laws are
:mod:`vicjax.control`'s, written here in NumPy:

    opspace:  tau = S1 [-K_qp (q - q*) - Kd qd] + S2 J^T F + (I - J^T (J J^T + lambda I)^-1 J)(-Kn (q - q*))
    torque:   tau = u
    joint_pd: tau = -Kp (q - u) - Kd qd

each clipped at the joint torque limits (the simulator adds gravity compensation). The
controller reads the joint state after the last step and the kinematics of that step's forward
pass, as :func:`mujoco.mj_step` and :func:`mujoco.mjx.step` leave them; the state ``x`` and the
tip are read after a fresh ``mj_kinematics`` / ``mj_comPos``, as the JAX backend does.

Per trial, the callback carries the integration state (``qpos``, ``qvel``, ``act``, the solver's
``qacc_warmstart``) and the trial's model changes (the work body's position, the held body's
position and orientation). Native MuJoCo is deterministic on one thread, so the same seed gives
the same rollout. In free motion it follows MJX's JAX backend to float32 rounding
(``tests/test_physics_impl.py``); in contact MJX's collision and solver differ from MuJoCo's, so
trajectories part there (``python benchmarks/bench_native_rollout.py``).
"""

from __future__ import annotations

import copy
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

POINT_OFFSET = 0.05  # m, as vicjax.sim.env.POINT_OFFSET (a test checks they agree)
GRAVITY = np.array([0.0, 0.0, -9.81])


def _index(adrs) -> slice | np.ndarray:
    """``adrs`` as a slice where they are consecutive (a view, not a copy, when indexing), else an index array."""
    a = np.asarray(adrs)
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


class NativePhysics:
    """The host side of ``impl="native"`` for one environment (its task, controller and gains).

    Args:
      env: the :class:`vicjax.sim.env.MJXEnv` (its ``task``, ``control``, ``gains``, ``arm``,
        ``n_substeps``).
    """

    def __init__(self, env):
        task = env.task
        self.task, self.control, self.n_substeps = task, env.control, env.n_substeps
        self.m = task.mj_model  # the template of the trials' copies (never written)
        self.qa, self.da = _index(task.qpos_adr), _index(task.dof_adr)
        self.tcp, self.tcp_body = task.tcp_site, int(self.m.site_bodyid[task.tcp_site])
        self.lim = np.asarray(task.torque_limit, float)
        g = env.gains
        if env.control == "opspace":
            self.kp, self.kd = np.asarray(g.kp, float), np.asarray(g.kd, float)
            self.s1, self.s2, self.kn = np.asarray(g.s1, float), np.asarray(g.s2, float), np.asarray(g.kn, float)
            self.task_kp = np.asarray(g.task_kp, float) if g.task_kp else None
            self.damping = float(g.damping)
        elif env.control == "joint_pd":
            self.kp, self.kd = np.asarray(g.kp, float), np.asarray(g.kd, float)
        self.mg = self.m.body_subtreemass[task.ft_body] * GRAVITY
        g1, g2, g3 = self.mg
        self._mg_cross = np.array([[0.0, -g3, g2], [g3, 0.0, -g1], [-g2, g1, 0.0]])  # l @ this = l x mg
        self._eye6 = np.eye(6)
        self.nq, self.nv, self.na = self.m.nq, self.m.nv, self.m.na
        # One pool of (model copy, data) pairs and one lock: XLA may call back from several
        # threads. (Thread-local data would be freed on XLA's worker threads as they exit,
        # outside Python's thread state.)
        self._lock = threading.Lock()
        self._trial_pool: list = []
        self._jp, self._jr = np.zeros((3, self.nv)), np.zeros((3, self.nv))

    # ---- host-side pieces ----
    def _jac(self, d, point, jp, jr):
        mujoco.mj_jac(self.m, d, jp, jr, point, self.tcp_body)
        return jp[:, self.da], jr[:, self.da]

    def _observe(self, d, jp, jr) -> tuple[np.ndarray, np.ndarray, float]:
        """``(x [32] without F/T, tip in the goal frame [3], tilt (deg))`` after fresh kinematics."""
        t = self.task
        q, qd = d.qpos[self.qa], d.qvel[self.da]
        p0, R = d.site_xpos[self.tcp].copy(), d.site_xmat[self.tcp].reshape(3, 3)
        pts = [p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]]
        vel = [self._jac(d, p, jp, jr)[0] @ qd for p in pts]
        gp, gR = d.site_xpos[t.goal_site], d.site_xmat[t.goal_site].reshape(3, 3)
        tip = gR.T @ (d.site_xpos[t.part_tip_site] - gp)
        cos = np.clip(-d.xmat[t.held_body].reshape(3, 3)[:, 2] @ gR[:, 2], -1.0, 1.0)
        return np.concatenate([q, qd, *pts, *vel]), tip, float(np.degrees(np.arccos(cos)))

    def _set_trial(self, m, d, pose, state):
        t = self.task
        m.body_pos[t.work_body] = pose[:3]
        m.body_pos[t.held_body] = pose[3:6]
        m.body_quat[t.held_body] = pose[6:10]
        nq, nv, na = self.nq, self.nv, self.na
        d.qpos[:] = state[:nq]
        d.qvel[:] = state[nq:nq + nv]
        if na:
            d.act[:] = state[nq + nv:nq + nv + na]
        d.qacc_warmstart[:] = state[nq + nv + na:]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)

    def _get_state(self, d) -> np.ndarray:
        return np.concatenate([d.qpos, d.qvel, d.act, d.qacc_warmstart])

    @property
    def state_size(self) -> int:
        """Length of the carried integration state: ``nq + nv + na + nv``."""
        return self.nq + 2 * self.nv + self.na

    def host_observe(self, pose, state):
        """Host callback: the observation of each trial's state (batched over leading axes)."""
        pose, state = np.asarray(pose, np.float64), np.asarray(state, np.float64)
        lead = state.shape[:-1]
        P, S = pose.reshape(-1, pose.shape[-1]), state.reshape(-1, state.shape[-1])
        xs, tips, tilts = [], [], []
        with self._lock:
            for i, (m, d, _) in enumerate(self._pool(S.shape[0])):
                self._set_trial(m, d, P[i], S[i])
                x, tip, tilt = self._observe(d, self._jp, self._jr)
                xs.append(x), tips.append(tip), tilts.append(tilt)
        f32 = lambda a, *s: np.asarray(a, np.float32).reshape(lead + s)  # noqa: E731
        return f32(xs, 32), f32(tips, 3), f32(tilts)

    def _pool(self, n: int) -> list[tuple[mujoco.MjModel, mujoco.MjData, tuple]]:
        """``n`` (model copy, data, :meth:`_views` of the data) triples, one per trial stepped
        together (grown on demand)."""
        while len(self._trial_pool) < n:
            m = copy.deepcopy(self.m)
            d = mujoco.MjData(m)
            self._trial_pool.append((m, d, self._views(d)))
        return self._trial_pool[:n]

    def _views(self, d: mujoco.MjData) -> tuple:
        """What a substep reads and writes of ``d``, as NumPy views into its buffers:
        ``(q, qd, ctrl, tcp position, F/T reading, F/T site rotation [3, 3], F/T body's
        subtree centre of mass, F/T site position)``."""
        t = self.task
        return (d.qpos[self.qa], d.qvel[self.da], d.ctrl, d.site_xpos[self.tcp], d.sensordata[t.ft_adr: t.ft_adr + 6],
                d.site_xmat[t.ft_site].reshape(3, 3), d.subtree_com[t.ft_body], d.site_xpos[t.ft_site])

    def host_step(self, pose, state, u, q_star):
        """Host callback: one control step of every trial (batched over leading axes).

        The trials advance together, substep by substep, each in its own model copy (its body
        poses) and data; the torque law and the F/T reading are evaluated for all of them at
        once in NumPy. Returns ``(state', mean F/T reading [6], most negative contact distance
        (1 if none), x' [32], tip' [3], tilt')``.

        A trial whose simulation diverges (MuJoCo's bad-state warnings: NaN, Inf or a huge value
        in ``qpos``, ``qvel`` or ``qacc``, after which MuJoCo resets it to its start) or that arrives with a
        non-finite state returns NaN in every output, as MJX's JAX backend propagates NaN, so the
        train step's checks see it instead of a trial quietly back at its start.
        """
        pose, state = np.asarray(pose, np.float64), np.asarray(state, np.float64)
        u, q_star = np.asarray(u, np.float64), np.asarray(q_star, np.float64)
        lead = state.shape[:-1]
        P, S = pose.reshape(-1, pose.shape[-1]), state.reshape(-1, state.shape[-1])
        U, Q = u.reshape(-1, u.shape[-1]), q_star.reshape(-1, 7)
        n = S.shape[0]
        jp, jr = self._jp, self._jr
        bad = ~(np.isfinite(S).all(axis=1) & np.isfinite(P).all(axis=1) & np.isfinite(U).all(axis=1))
        W = mujoco.mjtWarning
        diverged = [int(W.mjWARN_BADQPOS), int(W.mjWARN_BADQVEL), int(W.mjWARN_BADQACC)]
        with self._lock:
            pool = self._pool(n)
            for i, (m, d, _) in enumerate(pool):
                if not bad[i]:
                    self._set_trial(m, d, P[i], S[i])
                    for w in diverged:
                        d.warning[w].number = 0
            live = [(i, m, d, v) for i, (m, d, v) in enumerate(pool) if not bad[i]]
            ft_sum, mind = np.zeros((n, 6)), np.ones(n)
            J = np.zeros((n, 6, 7))
            q, qd = np.zeros((n, 7)), np.zeros((n, 7))
            raw, R, lever = np.zeros((n, 6)), np.zeros((n, 3, 3)), np.zeros((n, 3))
            opspace, da, tcp_body = self.control == "opspace", self.da, self.tcp_body
            for _ in range(self.n_substeps):
                for i, m, d, v in live:
                    q[i], qd[i] = v[0], v[1]
                    if opspace:
                        mujoco.mj_jac(m, d, jp, jr, v[3], tcp_body)
                        J[i, :3], J[i, 3:] = jp[:, da], jr[:, da]
                tau = self._command_batch(J, q, qd, U, Q)
                for i, m, d, v in live:
                    v[2][:] = tau[i]
                    mujoco.mj_step(m, d)
                    raw[i], R[i] = v[4], v[5]
                    lever[i] = v[6] - v[7]
                    if d.ncon:
                        mind[i] = min(mind[i], d.contact.dist[:d.ncon].min())
                # R^T mg and R^T (lever x mg) of every trial, as row vectors times R
                ft_sum[:, :3] += raw[:, :3] + (self.mg @ R)
                ft_sum[:, 3:] += raw[:, 3:] + (((lever @ self._mg_cross)[:, None, :]) @ R)[:, 0]
            # MuJoCo counts each warning; a trial that diverged in any substep (and was reset to
            # its start by MuJoCo) is marked here and returns NaN below.
            for i, m, d, v in live:
                if any(d.warning[w].number for w in diverged):
                    bad[i] = True
            states, obs = [], []
            nan_obs = (np.full(32, np.nan), np.full(3, np.nan), np.nan)
            for i, (m, d, _) in enumerate(pool):
                if bad[i]:
                    states.append(np.full(S.shape[-1], np.nan))
                    obs.append(nan_obs)
                    continue
                states.append(self._get_state(d))
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                obs.append(self._observe(d, jp, jr))
            ft_sum[bad], mind[bad] = np.nan, np.nan
        f32 = lambda a, *s: np.asarray(a, np.float32).reshape(lead + s)  # noqa: E731
        return (f32(states, S.shape[-1]), f32(ft_sum / self.n_substeps, 6), f32(mind), f32([o[0] for o in obs], 32),
                f32([o[1] for o in obs], 3), f32([o[2] for o in obs]))

    def _command_batch(self, J, q, qd, u, q_star) -> np.ndarray:
        """The torque law for ``n`` trials at once: ``J [n, 6, 7]``, ``q, qd [n, 7]``, ``u [n, dU]``."""
        if self.control == "torque":
            tau = u
        elif self.control == "joint_pd":
            tau = -self.kp * (q - u) - self.kd * qd
        else:
            dq = q - q_star
            rowT = lambda v: (v[:, None, :] @ J)[:, 0]  # noqa: E731  (J^T v of every trial)
            if self.task_kp is not None:
                stiff = rowT(self.task_kp * (J @ dq[:, :, None])[..., 0])
            else:
                stiff = self.kp * dq
            tau = self.s1 * (-stiff - self.kd * qd) + self.s2 * rowT(u)
            if self.kn.any():  # (I - J^T (J J^T + lambda I)^-1 J)(-Kn dq), without forming the projector
                b = self.kn * dq
                z = np.linalg.solve(J @ J.transpose(0, 2, 1) + self.damping * self._eye6, J @ b[:, :, None])
                tau = tau - b + rowT(z[..., 0])
        return np.clip(tau, -self.lim, self.lim)

    # ---- JAX side ----
    def observe(self, pose: jax.Array, state: jax.Array):
        """``(x [32], tip [3], tilt [])`` of one trial (vmappable; float32)."""
        shapes = (jax.ShapeDtypeStruct((32,), jnp.float32), jax.ShapeDtypeStruct((3,), jnp.float32),
                  jax.ShapeDtypeStruct((), jnp.float32))
        return jax.pure_callback(self.host_observe, shapes, pose, state, vmap_method="broadcast_all")

    def step(self, pose: jax.Array, state: jax.Array, u: jax.Array, q_star: jax.Array):
        """One control step of one trial (vmappable): ``(state', ft_mean [6], min_dist, x' [32], tip' [3], tilt')``."""
        shapes = (jax.ShapeDtypeStruct(state.shape, jnp.float32), jax.ShapeDtypeStruct((6,), jnp.float32),
                  jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((32,), jnp.float32),
                  jax.ShapeDtypeStruct((3,), jnp.float32), jax.ShapeDtypeStruct((), jnp.float32))
        return jax.pure_callback(self.host_step, shapes, pose, state, u, q_star, vmap_method="broadcast_all")
