"""Scale past one device with ``jax.sharding``: batch axes split over a device mesh.

vicjax's batch axes are independent of each other (rollouts, initial conditions, seeds),
so scaling out is data parallelism: a one-axis ``Mesh`` over the devices, arrays laid out
with ``NamedSharding(mesh, PartitionSpec(..., "batch", ...))`` on their batch axis, and the
same jit-compiled programs, which XLA's SPMD partitioner splits over the devices (it
inserts the few collectives itself, e.g. the S-step's mean over all conditions' samples,
where the network's parameters are replicated). Nothing here changes the maths: a sharded
run gives the results of the unsharded run with the same seed, up to float rounding of
cross-device sums (``tests/test_sharding.py``).

What is sharded, and where:

- Rollouts (``shard_rollout``): the sample axis ``N`` of ``env.rollout``, from outside
  (``out_shardings`` on ``Samples``; the partitioner propagates it back through the
  rollout's ``vmap``/``scan``; the per-sample keys come from one ``split``, which JAX's
  partitionable threefry generates shard-locally).
- Rollouts of many conditions (``shard_condition_rollouts``): the condition axis ``M``.
- The train step (``shard_train_step``): the condition axis ``M`` of a ``TrainState``
  (local controllers, dynamics buffers and priors, step sizes, eta), network and
  optimiser state replicated.
- Seeds (``shard_seeds``): every leaf of a ``jax.vmap``-batched ``TrainState`` and the
  key batch, split over the seed axis (the form ``vicjax.run.train_loop`` uses for
  ``--seeds``).

Caveat (CPU only): with jaxlib <= 0.10, several host devices
(``--xla_force_host_platform_device_count``) on a machine with few cores deadlock in
jaxlib's batched LAPACK kernels (Cholesky splits its batch over the same thread pool the
device programs run on, and every thread ends up waiting); the train step and MJX call
Cholesky. GPUs are not affected; jaxlib 0.11.2 removed that code path.

The C-step's batched eta candidates live inside one condition's C-step and are not
sharded separately (a condition is the unit of work per device).

Several hosts (not testable on one machine): start every process with the same program
and seed, call ``initialize_distributed()`` (``jax.distributed.initialize``) before any
other JAX call, then ``make_mesh()`` spans ``jax.devices()``, all devices of all hosts,
and the functions below work unchanged: inputs are either created inside jit (``init``)
or are the same host values on every process (keys, conditions), which ``device_put``
lays out over the global mesh. Metrics come back replicated; read them with
``jax.device_get`` on any process (or only on ``jax.process_index() == 0``).

Example:
  >>> mesh = make_mesh()                       # all local devices
  >>> roll = shard_rollout(env, policy_fn, 64, mesh)
  >>> samples = roll(params, jax.random.key(0), env.default_condition())
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from vicjax.types import Samples

AXIS = "batch"
"""Name of the mesh axis that batch axes are split over."""

CONDITION_FIELDS = ("conditions", "local", "eta", "step_mult", "prev_obj", "pred_obj", "buffer", "dyn_prior")
"""``TrainState`` fields whose leaves carry the condition axis ``M`` first."""


# ---------------------------------------------------------------------------------- meshes


def initialize_distributed(**kwargs) -> None:
    """Join a multi-host JAX job (``jax.distributed.initialize(**kwargs)``); call it first.

    On a SLURM / Cloud TPU / Open MPI cluster JAX finds the coordinator by itself
    (``initialize_distributed()``); elsewhere pass ``coordinator_address="host:port"``,
    ``num_processes`` and ``process_id`` (and ``local_device_ids`` if a process owns only
    some GPUs). After it, ``jax.devices()`` lists every host's devices and ``make_mesh()``
    spans them all. Not needed (and not to be called) on a single machine.
    """
    jax.distributed.initialize(**kwargs)


def select_devices(devices: int | Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices to use: ``None`` all of ``jax.devices()``, an int ``n`` its first ``n``, or a list.

    Raises:
      ValueError: ``n`` outside ``[1, len(jax.devices())]`` or an empty list.
    """
    available = jax.devices()
    if devices is None:
        return list(available)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        n = int(devices)
        if not 1 <= n <= len(available):
            raise ValueError(f"devices: need 1 <= n <= {len(available)} (the devices JAX sees: "
                             f"{available[0].platform} x{len(available)}), got {n}")
        return list(available[:n])
    devs = list(devices)
    if not devs:
        raise ValueError("devices: empty device list")
    if len(set(devs)) != len(devs):
        raise ValueError("devices: the same device is listed twice")
    return devs


def make_mesh(devices: int | Sequence[jax.Device] | None = None, axis_name: str = AXIS) -> Mesh:
    """A one-axis ``Mesh`` of ``devices`` (``None``: all; an int ``n``: the first ``n`` of ``jax.devices()``).

    This is what the ``--devices`` option of ``vicjax-train`` / the experiment runner maps to.

    Returns:
      ``Mesh`` with the single axis ``axis_name`` of size ``n``.
    """
    return Mesh(np.asarray(select_devices(devices), dtype=object), (axis_name,))


def mesh_for_batch(devices: int | None, batch: int, axis_name: str = AXIS) -> Mesh | None:
    """The mesh for a ``--devices`` option over a batch axis of size ``batch`` (seeds or conditions).

    Args:
      devices: ``None`` (the default: all devices) or the number to use.
      batch: the size of the axis to split.

    Returns:
      ``None`` when one device is used (the plain, unsharded program), else a mesh of
      ``n`` devices: ``n = devices`` when given (it must divide ``batch``), else the largest
      count ``<= len(jax.devices())`` that divides ``batch`` (so the default never fails).

    Raises:
      ValueError: an explicit ``devices`` that is out of range or does not divide ``batch``.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if devices is None:
        n = max(d for d in range(1, len(jax.devices()) + 1) if batch % d == 0)
    else:
        n = len(select_devices(devices))
        if batch % n:
            raise ValueError(f"--devices {n} does not divide the batch axis being split ({batch}: seeds if "
                             f"--seeds > 1, else conditions); use a divisor of {batch}")
    return None if n == 1 else make_mesh(n, axis_name)


def batch_sharding(mesh: Mesh, ndim: int, axis: int = 0) -> NamedSharding:
    """``NamedSharding`` of an ``ndim``-array split along ``axis`` over the mesh's (first) axis."""
    if not 0 <= axis < ndim:
        raise ValueError(f"batch axis {axis} out of range for a {ndim}-d array")
    spec = [None] * ndim
    spec[axis] = mesh.axis_names[0]
    return NamedSharding(mesh, PartitionSpec(*spec))


def replicated(mesh: Mesh) -> NamedSharding:
    """``NamedSharding`` of an array held whole on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def _size(mesh: Mesh) -> int:
    return int(mesh.devices.size)


def _check_divisible(what: str, n: int, mesh: Mesh) -> None:
    d = _size(mesh)
    if n % d:
        raise ValueError(f"{what} = {n} is not a multiple of the {d} devices of the mesh; "
                         f"use a multiple of {d} or fewer devices (--devices)")


def tree_batch_sharding(tree, mesh: Mesh, axis: int = 0):
    """Per-leaf ``batch_sharding`` (leaves are arrays or ``ShapeDtypeStruct``s with a batch ``axis``).

    Raises:
      ValueError: a leaf without the axis, or batch sizes that differ or do not divide the mesh.
    """
    leaves = jax.tree.leaves(tree)
    sizes = set()
    for leaf in leaves:
        shape = np.shape(leaf) if not hasattr(leaf, "shape") else leaf.shape
        if len(shape) <= axis:
            raise ValueError(f"leaf of shape {list(shape)} has no batch axis {axis}")
        sizes.add(shape[axis])
    if len(sizes) > 1:
        raise ValueError(f"leaves disagree on the batch axis size: {sorted(sizes)}")
    if sizes:
        _check_divisible("batch size", sizes.pop(), mesh)
    return jax.tree.map(lambda leaf: batch_sharding(mesh, len(leaf.shape), axis), tree)


def shard_batch(tree, mesh: Mesh, axis: int = 0):
    """``device_put`` every leaf of ``tree`` split along ``axis`` over ``mesh`` (keys included)."""
    return jax.device_put(tree, tree_batch_sharding(tree, mesh, axis))


def replicate(tree, mesh: Mesh):
    """``device_put`` every leaf of ``tree`` whole onto every device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


# ---------------------------------------------------------------------------------- rollouts


def _samples_sharding(mesh: Mesh, lead: int = 0) -> Samples:
    """``Samples`` shardings split along axis 0, with ``lead`` extra leading axes."""
    nd = {"x": 3, "u": 3, "ft": 3, "success": 1}
    return Samples(**{k: batch_sharding(mesh, v + lead, 0) for k, v in nd.items()})


def shard_rollout(env, policy_fn: Callable, num_samples: int, mesh: Mesh, noise_scale: float = 1.0):
    """``env.rollout`` with its sample axis split over ``mesh`` (jit-compiled).

    Args:
      env: an environment of the contract ``vicjax.types.Env``.
      policy_fn: ``(params, x_t [dX], ft_t [6], t, eps_t [dU]) -> u_t [dU]``.
      num_samples: ``N``, a multiple of the mesh size.
      mesh: from ``make_mesh``.
      noise_scale: passed to ``env.rollout``.

    Returns:
      ``fn(params, key, cond) -> Samples(x [N,T,dX], u [N,T,dU], ft [N,T,6], success [N])``,
      the same values as ``env.rollout(policy_fn, params, key, N, cond, noise_scale)``,
      each leaf split over the devices along ``N``.
    """
    num_samples = int(num_samples)
    _check_divisible("num_samples", num_samples, mesh)
    out = _samples_sharding(mesh, 0)

    def run(params, key, cond):
        return env.rollout(policy_fn, params, key, num_samples, cond, noise_scale)

    jitted = jax.jit(run, out_shardings=out)

    def fn(params, key, cond):
        return jitted(*replicate((params, key, cond), mesh))

    fn.jitted = jitted
    return fn


def shard_condition_rollouts(env, policy_fn: Callable, num_samples: int, mesh: Mesh, noise_scale: float = 1.0,
                             batched_params: bool = False):
    """Rollouts of ``M`` conditions at once, the condition axis split over ``mesh``.

    Args:
      env, policy_fn, noise_scale: as ``shard_rollout``.
      num_samples: ``N`` rollouts per condition (static).
      mesh: from ``make_mesh``; ``M`` must be a multiple of its size.
      batched_params: ``params`` carry a leading ``M`` axis (one controller per condition,
        as the train step's local controllers), else they are shared (replicated).

    Returns:
      ``fn(params, keys [M], conds [M, ...]) -> Samples`` with leaves ``[M, N, ...]``, equal to
      ``jax.vmap(lambda p, k, c: env.rollout(policy_fn, p, k, N, c))`` over the conditions.
    """
    num_samples = int(num_samples)

    def one(p, k, c):
        return env.rollout(policy_fn, p, k, num_samples, c, noise_scale)

    batched = jax.vmap(one, in_axes=(0 if batched_params else None, 0, 0))
    jitted = jax.jit(batched, out_shardings=_samples_sharding(mesh, 1))

    def fn(params, keys, conds):
        M = jax.tree.leaves(keys)[0].shape[0]
        _check_divisible("conditions M", M, mesh)
        params = shard_batch(params, mesh) if batched_params else replicate(params, mesh)
        return jitted(params, shard_batch(keys, mesh), shard_batch(conds, mesh))

    fn.jitted = jitted
    return fn


# ---------------------------------------------------------------------------------- train step


def train_state_sharding(state, mesh: Mesh):
    """Shardings of a ``vicjax.mdgps.TrainState``: condition axis ``M`` split, the rest replicated.

    Args:
      state: a ``TrainState`` (arrays or ``ShapeDtypeStruct``s from ``jax.eval_shape``), unbatched.

    Returns:
      A ``TrainState`` of ``NamedSharding``s.

    Raises:
      ValueError: ``M`` not a multiple of the mesh size.
    """
    rep = replicated(mesh)
    M = jax.tree.leaves(state.conditions)[0].shape[0]
    _check_divisible("conditions M", M, mesh)
    fields = {}
    for name in state._fields:
        value = getattr(state, name)
        if name in CONDITION_FIELDS:
            fields[name] = jax.tree.map(lambda a: batch_sharding(mesh, len(a.shape), 0), value)
        else:
            fields[name] = jax.tree.map(lambda a: rep, value)
    return type(state)(**fields)


def shard_train_step(init_fn: Callable, train_step: Callable, mesh: Mesh):
    """Wrap ``make_train``'s ``(init_fn, train_step)`` so the condition axis is split over ``mesh``.

    Args:
      init_fn: ``init_fn(key) -> TrainState``.
      train_step: ``train_step(state, key) -> (state, metrics)``.
      mesh: from ``make_mesh``; the number of conditions ``M`` must be a multiple of its size.

    Returns:
      ``(init, step)`` with the signatures of the inputs: ``init(key)`` returns a ``TrainState``
      laid out by ``train_state_sharding``; ``step(state, key)`` keeps that layout (a state
      restored from a checkpoint on one device is re-laid out first). Metrics are replicated.
    """
    template = jax.eval_shape(init_fn, jax.random.key(0))
    sh = train_state_sharding(template, mesh)
    rep = replicated(mesh)
    init_j = jax.jit(init_fn, out_shardings=sh)

    def body(state, key):
        new_state, metrics = train_step(state, key)
        return jax.lax.with_sharding_constraint(new_state, sh), metrics

    step_j = jax.jit(body, out_shardings=(sh, rep))

    def init(key):
        return init_j(replicate(key, mesh))

    def step(state, key):
        return step_j(jax.device_put(state, sh), replicate(key, mesh))

    init.jitted, step.jitted, step.sharding = init_j, step_j, sh
    return init, step


def shard_seeds(init_fn: Callable, train_step: Callable, mesh: Mesh):
    """``jax.vmap`` over seeds with the seed axis split over ``mesh`` (``--seeds S``).

    Args:
      init_fn: ``init_fn(key) -> state`` (unbatched).
      train_step: ``train_step(state, key) -> (state, metrics)`` (unbatched).
      mesh: from ``make_mesh``; the number of seeds ``S`` must be a multiple of its size.

    Returns:
      ``(init, step)``: ``init(keys [S]) -> state`` with every leaf ``[S, ...]`` split along
      ``S``, and ``step(state, keys [S]) -> (state, metrics)`` keeping that layout (metrics
      ``[S, ...]``, also split); the same values as ``jax.vmap(init_fn)`` / ``jax.vmap(train_step)``.
      Drop-in for the ``jax.vmap(init)`` / ``jax.vmap(step)`` of ``vicjax.run.train_loop``.
    """
    v_init, v_step = jax.vmap(init_fn), jax.vmap(train_step)
    cache: dict[tuple, Any] = {}

    def compiled(S: int):
        if S not in cache:
            _check_divisible("seeds S", S, mesh)
            keys_t = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), S))
            state_t = jax.eval_shape(v_init, keys_t)
            sh = tree_batch_sharding(state_t, mesh)
            metrics_t = jax.eval_shape(v_step, state_t, keys_t)[1]
            msh = tree_batch_sharding(metrics_t, mesh)
            cache[S] = (jax.jit(v_init, out_shardings=sh), jax.jit(v_step, out_shardings=(sh, msh)), sh)
        return cache[S]

    def init(keys):
        S = keys.shape[0]
        init_j, _, _ = compiled(S)
        return init_j(shard_batch(keys, mesh))

    def step(state, keys):
        S = keys.shape[0]
        _, step_j, sh = compiled(S)
        return step_j(jax.device_put(state, sh), shard_batch(keys, mesh))

    init.compiled = step.compiled = compiled
    return init, step


def describe(mesh: Mesh) -> str:
    """One line naming the mesh's devices, e.g. ``'4 x cpu (batch)'``."""
    devs = mesh.devices.ravel()
    kinds = sorted({getattr(d, "device_kind", d.platform) for d in devs})
    return f"{devs.size} x {', '.join(kinds)} ({', '.join(mesh.axis_names)})"


__all__ = [
    "AXIS",
    "CONDITION_FIELDS",
    "batch_sharding",
    "describe",
    "initialize_distributed",
    "make_mesh",
    "mesh_for_batch",
    "replicate",
    "replicated",
    "select_devices",
    "shard_batch",
    "shard_condition_rollouts",
    "shard_rollout",
    "shard_seeds",
    "shard_train_step",
    "train_state_sharding",
    "tree_batch_sharding",
]
