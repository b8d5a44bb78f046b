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

Several processes (hosts): start the same program with the same options and seed on every
host, call ``initialize_distributed(coordinator_address="host0:port", num_processes=P,
process_id=i)`` (``jax.distributed.initialize``) before any other JAX call, and
``jax.devices()`` lists every process's devices. ``make_mesh(n)`` / ``mesh_for_batch`` then
take ``n / P`` devices of each process (``n`` a multiple of ``P``), and the functions below
work unchanged: inputs are either created inside jit (``init``) or are the same host
values on every process (keys, conditions), which ``put`` (``shard_batch``, ``replicate``)
lays out over the global mesh, each process filling its own devices. Arrays split over the mesh are then not whole on any one process: ``fully_addressable``
gathers them (every process calls it, a collective), ``broadcast_from_primary`` sends
process 0's values to all, ``primary_first`` runs a step (writing files, reading a
checkpoint) on process 0 alone and tells the others whether it failed. ``vicjax.run.train_loop``
uses them so that only process 0 writes metrics and checkpoints, and ``vicjax-train
--coordinator HOST:PORT --num-processes P --process-id I`` starts such a process. On CPUs the
processes' collectives run over gloo. Tested on one machine: 2 processes of 2 forced host
devices each, on localhost, train to the metrics of one process with 4 devices
(``tests/test_multiprocess.py``).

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


class PeerError(RuntimeError):
    """Another process of a multi-process job failed at a step all of them take together."""


def parse_coordinator(address: str) -> tuple[str, int]:
    """``(host, port)`` of a ``HOST:PORT`` coordinator address (``[v6addr]:PORT`` for IPv6).

    Raises:
      ValueError: no port, a port that is not an integer in ``1..65535``, or no host.
    """
    text = str(address).strip()
    host, sep, port = text.rpartition(":")
    if not sep or not port:
        raise ValueError(f"--coordinator {address!r} needs a port: HOST:PORT, e.g. 10.0.0.1:8476 "
                         "(the address of the host of process 0 and a free port on it)")
    if not host or host in ("[]",):
        raise ValueError(f"--coordinator {address!r} needs a host before the port: HOST:PORT, e.g. 10.0.0.1:{port}")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--coordinator {address!r}: the port must be an integer from 1 to 65535, got {port!r}")
    return host, int(port)


def check_process_args(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """Check a multi-process job's ``coordinator``, ``num_processes`` and ``process_id`` (all or none).

    Raises:
      ValueError: one given without the others, ``num_processes < 1``, ``process_id`` outside
        ``[0, num_processes)``, or a bad ``coordinator`` (:func:`parse_coordinator`); the
        message names the command-line option.
    """
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    missing = [k for k, v in given.items() if v is None]
    if len(missing) == len(given):
        return
    if missing:
        have = ", ".join(k for k, v in given.items() if v is not None)
        raise ValueError(f"{have} given without {' and '.join(missing)}: a process of a multi-process job needs "
                         "all three (--coordinator HOST:PORT --num-processes N --process-id I, the same HOST:PORT "
                         "and N on every process, I = 0 .. N-1)")
    parse_coordinator(coordinator)
    for name, v in (("--num-processes", num_processes), ("--process-id", process_id)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {v!r}")
    if num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be one of 0 .. {num_processes - 1} (--num-processes {num_processes}), "
                         f"got {process_id}")


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, heartbeat_timeout_s: int = 100,
                           initialization_timeout_s: int = 300, shutdown_timeout_s: int = 300, **kwargs) -> None:
    """Join a multi-process JAX job (``jax.distributed.initialize``); call it before any other JAX call.

    On a SLURM / Cloud TPU / Open MPI cluster JAX finds the coordinator by itself
    (``initialize_distributed()``); elsewhere pass ``coordinator_address="host:port"`` (process
    0's host and a free port on it, the same on every process), ``num_processes`` and
    ``process_id`` (and ``local_device_ids`` if a process owns only some GPUs). After it,
    ``jax.devices()`` lists every process's devices and ``make_mesh()`` spans them all. CPU
    collectives run over gloo (JAX's default; set here unless another one was chosen). Not
    needed on a single process.

    Args:
      coordinator_address, num_processes, process_id: as ``jax.distributed.initialize``; all
        three or none (checked by :func:`check_process_args`).
      heartbeat_timeout_s: a process that sends no heartbeat for this long (it died, was
        killed or lost its network) is declared dead, and every other process aborts with
        JAX's "tasks are unhealthy (stopped sending heartbeats)" error instead of waiting on it.
      initialization_timeout_s: how long every process waits at start for all ``num_processes``
        to connect before it fails.
      shutdown_timeout_s: how long a finishing process waits at exit for the others to finish.
      **kwargs: passed on (``local_device_ids``, ``cluster_detection_method``, ...).

    Raises:
      ValueError: inconsistent arguments, or a timeout that is not a positive integer.
    """
    check_process_args(coordinator_address, num_processes, process_id)
    for name, v in (("heartbeat_timeout_s", heartbeat_timeout_s), ("initialization_timeout_s", initialization_timeout_s),
                    ("shutdown_timeout_s", shutdown_timeout_s)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
    if jax.config.jax_cpu_collectives_implementation in (None, "", "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id, heartbeat_timeout_seconds=int(heartbeat_timeout_s),
                               initialization_timeout=int(initialization_timeout_s),
                               shutdown_timeout_seconds=int(shutdown_timeout_s), **kwargs)


def is_primary() -> bool:
    """Whether this is process 0 of the job (always, with one process): the one that writes files."""
    return jax.process_index() == 0


def select_devices(devices: int | Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices to use: ``None`` all of ``jax.devices()``, an int ``n`` its first ``n``, or a list.

    With ``P > 1`` processes an int ``n`` must be a multiple of ``P``: the first ``n / P``
    devices of each process (a mesh every process takes part in equally), ordered by process.

    Raises:
      ValueError: ``n`` outside ``[1, len(jax.devices())]`` (or not a multiple of ``P``) or an
        empty list.
    """
    available = jax.devices()
    if devices is None:
        return list(available)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        n = int(devices)
        if not 1 <= n <= len(available):
            raise ValueError(f"devices: need 1 <= n <= {len(available)} (the devices JAX sees: "
                             f"{available[0].platform} x{len(available)}), got {n}")
        P = jax.process_count()
        if P == 1:
            return list(available[:n])
        if n % P:
            raise ValueError(f"devices: with {P} processes use a multiple of {P} devices (each process "
                             f"gives the same number), got {n}")
        per = n // P
        return [d for p in range(P) for d in [x for x in available if x.process_index == p][:per]]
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
      count ``<= len(jax.devices())`` that divides ``batch`` (so the default never fails on
      one process). With ``P > 1`` processes ``n`` is also a multiple of ``P`` (every process
      takes ``n / P`` of the batch) and never ``None``.

    Raises:
      ValueError: an explicit ``devices`` that is out of range or does not divide ``batch``;
        with ``P > 1`` processes, a ``batch`` that is not a multiple of ``P``.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    P = jax.process_count()
    if devices is None:
        n = max((d for d in range(1, len(jax.devices()) + 1) if batch % d == 0 and d % P == 0), default=None)
        if n is None:
            raise ValueError(f"the batch axis being split ({batch}: seeds if --seeds > 1, else conditions) cannot be "
                             f"shared by the {P} processes: use --seeds (or --conditions) a multiple of {P}")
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


def put(tree, shardings):
    """``jax.device_put(tree, shardings)`` that also takes this process's arrays onto a mesh of several processes.

    ``shardings`` is one ``Sharding`` or a tree of them matching ``tree``. With one process this
    is ``jax.device_put``. With several, a leaf that is whole on this process (a NumPy array, a
    single-device ``jax.Array``, a typed PRNG key) goes through its host value, which must be
    the same on every process (it is not compared: each process fills its own devices'
    shards from it); a leaf already laid out over the processes is re-laid out.
    """
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def from_host(host: np.ndarray, sharding):
        # each process fills its own devices' shards (jax.device_put would first compare the value
        # across processes, which NaNs, as in a diverged seed's state, never pass)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    def one(x, sharding):
        if isinstance(x, jax.core.Tracer) or (isinstance(x, jax.Array) and not x.is_fully_addressable):
            return jax.device_put(x, sharding)
        return _on_key_data(x, lambda a: from_host(np.asarray(a), sharding))

    if isinstance(shardings, jax.sharding.Sharding):
        return jax.tree.map(lambda x: one(x, shardings), tree)
    return jax.tree.map(one, tree, shardings)


def shard_batch(tree, mesh: Mesh, axis: int = 0):
    """``device_put`` every leaf of ``tree`` split along ``axis`` over ``mesh`` (keys included; :func:`put`)."""
    return put(tree, tree_batch_sharding(tree, mesh, axis))


def replicate(tree, mesh: Mesh):
    """``device_put`` every leaf of ``tree`` whole onto every device of ``mesh`` (:func:`put`)."""
    return put(tree, replicated(mesh))


# ---------------------------------------------------------------------------------- several processes


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _on_key_data(x, fn):
    """``fn(x)``; for a typed PRNG key, ``fn`` of its raw data, wrapped back into a key of the same impl."""
    if _is_key(x):
        return jax.random.wrap_key_data(fn(jax.random.key_data(x)), impl=x.dtype._impl)
    return fn(x)


def _gather_array(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return x


def _gather_leaf(x):
    return _on_key_data(x, _gather_array)


def fully_addressable(tree):
    """``tree`` with every leaf whole on this process: split arrays gathered, the rest as they are.

    A leaf split over the devices of several processes (not ``is_fully_addressable``) becomes
    a NumPy array of its global value (typed PRNG keys stay keys, on this process's default
    device). With several processes every one of them must call this with the same tree
    structure (it is a collective); with one process it returns ``tree`` unchanged.
    """
    if jax.process_count() == 1:
        return tree
    return jax.tree.map(_gather_leaf, tree)


def broadcast_from_primary(tree):
    """Process 0's values of ``tree`` on every process (a collective: every process calls it).

    Args:
      tree: a pytree of arrays (or ``ShapeDtypeStruct``s on the processes other than 0) of the
        same structure, shapes and dtypes on every process; only process 0's values are read.

    Returns:
      The tree of process 0's values, bit-exact (gathered, not summed): NumPy arrays, typed
      PRNG keys as keys on this process's default device. With one process: ``tree``.
    """
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    primary = is_primary()

    def one(x):
        key = _is_key(x)
        if key:
            impl = x.dtype._impl
            x = jax.random.key_data(x) if primary else jax.eval_shape(jax.random.key_data, x)
        host = np.asarray(x) if primary else np.zeros(x.shape, x.dtype)
        out = np.asarray(multihost_utils.process_allgather(host, tiled=False))[0]
        return jax.random.wrap_key_data(out, impl=impl) if key else out

    return jax.tree.map(one, tree)


def _broadcast_text(text: str | None) -> str | None:
    """Process 0's ``text`` (``None`` for none) on every process (a collective)."""
    data = np.frombuffer(text.encode(), np.uint8) if is_primary() and text is not None else None
    n = int(broadcast_from_primary(np.asarray(-1 if data is None else data.size, np.int64)))
    if n < 0:
        return None
    return bytes(broadcast_from_primary(data if is_primary() else np.zeros(n, np.uint8))).decode()


def differing_processes(text: str) -> list[int]:
    """The processes whose ``text`` differs from process 0's (a collective: every process calls it).

    Args:
      text: e.g. a process's job options as JSON.

    Returns:
      The process indices (ascending), the same list on every process; ``[]`` with one process.
    """
    if jax.process_count() == 1:
        return []
    import hashlib

    from jax.experimental import multihost_utils

    digest = np.frombuffer(hashlib.sha256(text.encode()).digest()[:8], np.int64)[0]
    every = np.asarray(multihost_utils.process_allgather(np.asarray(digest)))
    return [i for i in range(every.shape[0]) if every[i] != every[0]]


def primary_first(fn: Callable[[], Any], what: str) -> Any:
    """Run ``fn()`` on process 0 alone and tell every process how it went (a collective).

    With one process this is ``fn()``. With several, process 0 runs ``fn`` and every process
    then learns whether it raised: process 0 re-raises its exception, the others raise
    :class:`PeerError` quoting it, so that all of them stop together instead of waiting on
    each other.

    Args:
      fn: the step only process 0 takes (e.g. prepare the run directory, read a checkpoint).
      what: a few words naming the step, for the others' error message.

    Returns:
      ``fn()``'s value on process 0; ``None`` on the others.

    Raises:
      PeerError: on the other processes, when ``fn`` raised on process 0.
    """
    if jax.process_count() == 1:
        return fn()
    result, error, message = None, None, None
    if is_primary():
        try:
            result = fn()
        except Exception as e:  # re-raised below, once the others know
            error, message = e, f"{type(e).__name__}: {e}"
    message = _broadcast_text(message)
    if error is not None:
        error.vicjax_every_process = True
        raise error
    if message is not None:
        raise PeerError(f"process 0 failed to {what}: {message}")
    return result


def failed_on_every_process(error: BaseException) -> bool:
    """Whether every process of the job stopped on ``error`` together: a :class:`PeerError`, or the
    exception of process 0's step that :func:`primary_first` re-raised (the others got a
    ``PeerError`` for it). Always true with one process."""
    return jax.process_count() == 1 or isinstance(error, PeerError) or getattr(error, "vicjax_every_process", False)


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
        return step_j(put(state, sh), replicate(key, mesh))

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
        return step_j(put(state, sh), shard_batch(keys, mesh))

    init.compiled = step.compiled = compiled
    return init, step


def describe(mesh: Mesh) -> str:
    """One line naming the mesh's devices, e.g. ``'4 x cpu (batch)'`` (``'... over 2 processes'``)."""
    devs = mesh.devices.ravel()
    kinds = sorted({getattr(d, "device_kind", d.platform) for d in devs})
    procs = len({d.process_index for d in devs})
    return (f"{devs.size} x {', '.join(kinds)} ({', '.join(mesh.axis_names)})"
            + (f" over {procs} processes" if procs > 1 else ""))


__all__ = [
    "AXIS",
    "CONDITION_FIELDS",
    "PeerError",
    "batch_sharding",
    "broadcast_from_primary",
    "check_process_args",
    "describe",
    "differing_processes",
    "failed_on_every_process",
    "fully_addressable",
    "initialize_distributed",
    "is_primary",
    "make_mesh",
    "mesh_for_batch",
    "parse_coordinator",
    "primary_first",
    "put",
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
