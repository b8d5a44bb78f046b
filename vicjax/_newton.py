"""A fixed-trip-count driver for MJX's constraint solver (opt-in; aimed at GPUs).

MJX's ``solver.solve`` runs its Newton (or CG) iterations in a ``lax.while_loop`` that stops
at ``opt.iterations`` or when the cost stops improving. On a GPU every trip of a
data-dependent while loop reads its predicate back to the host, so a batch-4 physics step is
a chain of small kernels and host round trips (``benchmarks/README.md``, sessions 5 and 17:
~0.17 ms per Newton iteration, the solver as long as the rest of the fused step). In vicjax's
scenes this is the step's only data-dependent loop: the line search is already a
fixed-length ``scan``, and MJX's other while loops and one-trip "while gates" belong to the
tendon-capstan code, which the scenes do not use (here the gates are taken as ``lax.cond``,
a select under ``vmap``). :func:`solve_fixed_trips` computes the same iterations with a trip
count known at compile time: a ``lax.scan`` (or straight-line code) of exactly
``opt.iterations`` trips, each applying one solver iteration only where MJX's stopping test
still says "go on", so a converged problem stays as it is, as in the while loop.

It is the same algorithm built from MJX's own pieces (``Context.create``, ``_linesearch``,
``_update_constraint``, ``_update_gradient``; private API of mujoco-mjx, checked against the
versions in :data:`SUPPORTED`), so its results agree with ``mjx.step``'s to float rounding
(``tests/test_newton.py``). It does more arithmetic than the while loop (always the full trip
count): on a CPU it is 15-26% slower, and on a GPU too (one H100, the ``peg`` train step: 5.19 s
against 4.44 s, unrolled 5.06 s; ``benchmarks/README.md``, sessions 24-25): the while loop usually
stops before its cap, and the trips' host round trips cost less than the extra trips. Used
through :func:`fixed_trip_solver` (a context manager around the tracing of ``mjx.step``) or
``MJXEnv.solver_fixed_trips``.
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jnp
import mujoco

#: mujoco-mjx versions (major.minor) whose solver internals this driver was written against.
SUPPORTED = ("4.2",)

_lock = threading.RLock()


def _mjx_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("mujoco-mjx")
    except PackageNotFoundError:  # pragma: no cover - mjx is a core dependency
        return "unknown"


def check_supported() -> None:
    """Raise ``RuntimeError`` unless the installed mujoco-mjx is one this driver supports."""
    v = _mjx_version()
    if ".".join(v.split(".")[:2]) not in SUPPORTED:
        raise RuntimeError(
            f"vicjax's fixed-trip solver (MJXEnv.solver_fixed_trips) is written against MJX's solver "
            f"internals of mujoco-mjx {', '.join(SUPPORTED)}.x; this environment has mujoco-mjx {v}. "
            f"Turn the option off (solver_fixed_trips=False) or install mujoco-mjx {SUPPORTED[-1]}.x.")


def solve_fixed_trips(m, d, unroll: bool = False):
    """MJX's constraint solve with exactly ``m.opt.iterations`` trips (see the module docstring).

    Args:
      m: an ``mjx.Model`` (JAX backend), Newton or CG solver.
      d: an ``mjx.Data`` after the smooth dynamics (what ``mjx`` passes to ``solver.solve``).
      unroll: unroll the trips into straight-line code (no loop at all; a longer program that
        XLA may fuse across iterations) instead of a ``lax.scan``.

    Returns:
      ``d`` with ``qacc``, ``qfrc_constraint`` and the constraint forces set, as
      ``mujoco.mjx._src.solver.solve`` returns it.
    """
    from mujoco.mjx._src import constraint, math, solver
    from mujoco.mjx._src.types import DataJAX, DisableBit, OptionJAX, SolverType

    if not isinstance(m.opt._impl, OptionJAX) or not isinstance(d._impl, DataJAX):
        raise ValueError("solve_fixed_trips requires MJX's JAX backend (mjx.put_model / make_data default)")
    d = constraint.capstan_refresh_tref(m, d)
    newton = m.opt.solver == SolverType.NEWTON

    def go_on(ctx):  # MJX's stopping test, negated
        improvement = solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = solver._rescale(m, d, math.norm(ctx.grad))
        done = (ctx.solver_niter >= m.opt.iterations) | (improvement < m.opt.tolerance) | (gradient < m.opt.tolerance)
        return ~done

    def iterate(ctx):  # one solver iteration, gates as lax.cond
        ctx = solver._linesearch(m, d, ctx)
        prev_grad, prev_mgrad = ctx.grad, ctx.Mgrad
        ctx = solver._update_constraint(m, d, ctx, False)
        ctx = solver._update_gradient(m, d, ctx, False)
        if newton:
            search = -ctx.Mgrad
        else:  # Polak-Ribiere
            beta = jnp.dot(ctx.grad, ctx.Mgrad - prev_mgrad)
            beta = jnp.maximum(0, beta / jnp.maximum(mujoco.mjMINVAL, jnp.dot(prev_grad, prev_mgrad)))
            search = -ctx.Mgrad + beta * ctx.search
        return ctx.replace(search=search, solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smooth = solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = solver.Context.create(m, d)

    def trip(c, _):
        go = go_on(c)
        new = iterate(c)
        return jax.tree.map(lambda a, b: jnp.where(go, a, b), new, c), None

    ctx, _ = jax.lax.scan(trip, ctx, None, length=int(m.opt.iterations), unroll=bool(unroll))
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc,
                           "_impl.efc_force": ctx.efc_force})


def _solve_unrolled(m, d):
    """:func:`solve_fixed_trips` with the trips unrolled (a named function: MJX scopes it by name)."""
    return solve_fixed_trips(m, d, unroll=True)


MODES = (False, True, "unrolled")


def valid_mode(mode) -> bool:
    """Whether ``mode`` is one of :data:`MODES` (the bools by identity: ``0`` and ``1`` are not)."""
    return mode is False or mode is True or (isinstance(mode, str) and mode in MODES)


@contextlib.contextmanager
def fixed_trip_solver(mode: bool | str = True):
    """Within the block, ``mjx.step`` / ``mjx.forward`` *traced* there use :func:`solve_fixed_trips`.

    ``mode``: ``True`` (a ``lax.scan`` of the trips), ``"unrolled"`` (straight-line trips) or
    ``False`` (a no-op, for ``with fixed_trip_solver(flag):``). The switch acts at trace time
    (MJX's forward pass looks the solver up when it is traced), so wrap the call that is traced
    inside ``jit``, not the call of the compiled function. Re-entrant; other threads tracing
    MJX at the same time would see the switch too, so it holds a lock.
    """
    if not valid_mode(mode):
        raise ValueError(f"fixed_trip_solver mode must be one of {MODES}, got {mode!r}")
    if mode is False:
        yield
        return
    check_supported()
    from mujoco.mjx._src import solver
    with _lock:
        original = solver.solve
        solver.solve = solve_fixed_trips if mode is True else _solve_unrolled
        try:
            yield
        finally:
            solver.solve = original


__all__ = ["MODES", "SUPPORTED", "check_supported", "fixed_trip_solver", "solve_fixed_trips", "valid_mode"]
