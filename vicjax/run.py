"""The training loop of ``vicjax-train`` and of the Table I / II runner (``vicjax.experiments``).

``train_loop`` runs ``state, metrics = step(state, key)`` for a number of iterations, writes
one ``metrics.jsonl`` line and one checkpoint per iteration into a ``vicjax.rundir.RunDir``
(or keeps everything in memory with ``run=None``), and resumes a run cut off at any moment.
Each iteration's PRNG key is ``fold_in(key(seed), iteration)`` and the initial state's key
``fold_in(key(seed), 2^32 - 1)``, so a resumed run computes exactly what an uninterrupted
one does, and seed ``s`` of a several-seed run equals a single run with seed ``s``.
With several JAX processes (``vicjax.sharding.initialize_distributed``) every process runs
the loop and only process 0 touches the run directory.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vicjax import sharding, stats
from vicjax.config import to_jsonable
from vicjax.rundir import Checkpointer, MetricsLog, RunDir

def iteration_key(seed_key: jax.Array, iteration: int) -> jax.Array:
    """The PRNG key of ``iteration``: ``fold_in(seed_key, iteration)`` (same on resume)."""
    return jax.random.fold_in(seed_key, iteration)


def reduce_metrics(metrics: Mapping, seeds: int | None) -> dict:
    """One metrics row from a step's metrics pytree.

    Scalars stay scalars; with ``seeds`` (a leading seed axis), each scalar becomes its mean
    over seeds and the per-seed values go to ``row["per_seed"]``. Non-scalar entries
    (per-sample costs) are written as lists.
    """
    row, per_seed = {}, {}
    for k, v in metrics.items():
        v = np.asarray(v)
        if seeds is None:
            row[k] = v
        elif v.ndim == 1:
            row[k] = float(np.mean(v))
            per_seed[k] = v
        else:
            per_seed[k] = v
    if per_seed:
        row["per_seed"] = per_seed
    return row


@dataclasses.dataclass
class LoopResult:
    """What ``train_loop`` returns.

    Attributes:
      state: the final state (with a leading seed axis when ``seeds`` was given).
      rows: every metrics row of the run, iterations ``0 .. iterations-1``.
      resumed_from: completed iterations found on disk (0 for a fresh run).
    """

    state: Any
    rows: list[dict]
    resumed_from: int


def train_loop(
    run: RunDir | None,
    init: Callable[[jax.Array], Any],
    step: Callable[[Any, jax.Array], tuple[Any, Mapping]],
    *,
    seed: int,
    iterations: int,
    seeds: int | None = None,
    resume: bool = False,
    keep: int = 3,
    on_iteration: Callable[[dict], None] | None = None,
    mesh: Any = None,
    after_step: Callable[[int, Any, Any, Mapping], tuple[Any, bool]] | None = None,
) -> LoopResult:
    """Run (or resume) ``iterations`` iterations of ``state, metrics = step(state, key)`` in ``run``.

    Args:
      run: the prepared run directory (``vicjax.rundir.prepare_run_dir``), or ``None`` to keep
        everything in memory (no metrics file, no checkpoints, no ``resume``).
      init: ``init(key) -> state``, pure; its key is ``fold_in(key(seed), 2^32 - 1)``, distinct
        from every iteration's key.
      step: ``step(state, key) -> (state, metrics)``, pure (jit it once before passing);
        ``metrics`` is a flat mapping of scalars or small arrays (its own ``iteration``
        entry, if any, is replaced by the loop's). ``None`` when nothing is learned
        (then ``iterations`` must be 0: the run holds the initial state only).
      seed: the run's seed.
      iterations: total iterations of the run.
      seeds: train this many seeds at once with ``jax.vmap`` (seed ``seed + i`` each);
        ``None`` for one unbatched run.
      resume: restore the latest checkpoint and continue from it.
      keep: checkpoints to keep: the latest ``keep``, and those of each seed's best iteration
        (``vicjax.stats.best_checkpoints``: the highest sample success, then the lowest cost;
        from iteration 0 and from iteration 1, the first with a trained network), which
        ``vicjax-eval --iteration best`` evaluates.
      on_iteration: called with each new metrics row (for progress display).
      mesh: a ``jax.sharding.Mesh`` (``vicjax.sharding.mesh_for_batch``, ``--devices``) to
        split the seed axis (``seeds``) or else the condition axis of a ``TrainState`` over;
        ``None``: one device. With several JAX processes (``vicjax.sharding.initialize_distributed``)
        every process calls ``train_loop`` with the same arguments, the mesh spans their
        devices, and only process 0 reads and writes ``run`` (metrics, checkpoints; on
        ``resume`` it sends the restored state to the others).
      after_step: ``after_step(i, previous, state, metrics) -> (state, stop)``, called after
        iteration ``i`` with the states before and after it and its host metrics (leading
        seed axis with ``seeds``): the returned state is the one kept (e.g. converged seeds
        frozen at ``previous``, as ``vicjax.experiments`` does), ``stop`` ends the loop after
        this iteration. ``None``: keep every new state, run all ``iterations``.

    Returns:
      A ``LoopResult``; with several processes its state is whole on each of them (gathered).

    Raises:
      vicjax.sharding.PeerError: on processes other than 0, when process 0 could not resume
        (process 0 raises its own error, e.g. a ``CheckpointError``).
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    seed_keys = _seed_keys(seed, seeds)
    if seeds is None:
        init_fn, step_fn = init, step
    else:
        init_fn = jax.vmap(init)
        # one jitted program over the seeds: an eager vmap of the jitted step re-traces it when
        # other programs were traced in between (e.g. an evaluation in after_step)
        step_fn = jax.jit(jax.vmap(step)) if step is not None else None
    if mesh is not None and step is not None:  # batch axes over the mesh's devices (vicjax.sharding)
        init_fn, step_fn = (sharding.shard_seeds if seeds else sharding.shard_train_step)(init, step, mesh)
    if step_fn is None and iterations > 0:
        raise ValueError("step is None (nothing to learn) but iterations > 0")
    init_keys = _init_keys(seed_keys, seeds)
    multi = jax.process_count() > 1
    if run is None:
        if resume:
            raise ValueError("resume needs a run directory (run=None keeps nothing to resume from)")
        log, ckpt = None, _NoCheckpoints()
    elif sharding.is_primary():
        log, ckpt = MetricsLog(run.metrics_path), Checkpointer(run.checkpoint_path, keep=keep)
    else:  # several processes: process 0 alone writes the run directory
        log, ckpt = None, _NoCheckpoints()
    try:
        found = None
        if resume:
            found = sharding.primary_first(lambda: _restore_latest(ckpt, log, init_fn, init_keys),
                                           "read the run's latest checkpoint")
        latest = -1 if found is None else found[1]
        if multi and resume:
            latest = int(sharding.broadcast_from_primary(np.asarray(latest, np.int64)))
        if latest >= 0:
            state, done, rows = found if found is not None else (jax.eval_shape(init_fn, init_keys), latest, [])
            if multi:
                state = sharding.broadcast_from_primary(state)
        else:
            state = init_fn(init_keys)
            done, rows = 0, []
            ckpt.save(0, sharding.fully_addressable(state), {"iterations": 0})
        resumed_from = done
        for i in range(done, iterations):
            t0 = time.perf_counter()
            keys = (jax.vmap(iteration_key, in_axes=(0, None))(seed_keys, i) if seeds else iteration_key(seed_keys, i))
            previous = state
            state, metrics = step_fn(state, keys)
            metrics = jax.device_get(sharding.fully_addressable(jax.block_until_ready(metrics)))
            metrics = {k: v for k, v in metrics.items() if k not in ("iteration", "wall_s")}
            stop = False
            if after_step is not None:
                state, stop = after_step(i, previous, state, metrics)
            row = {"iteration": i, **reduce_metrics(metrics, seeds), "wall_s": time.perf_counter() - t0}
            if log is not None:
                log.append(row)
            row = json.loads(json.dumps(to_jsonable(row)))
            rows.append(row)
            # each seed's best controllers stay on disk, and its best trained network (from checkpoint 1 on)
            ckpt.protect(stats.best_checkpoints(rows) + stats.best_checkpoints(rows, start=1))
            ckpt.save(i + 1, sharding.fully_addressable(state), {"iterations": i + 1})
            if on_iteration is not None:
                on_iteration(row)
            if stop:
                break
        return LoopResult(state=sharding.fully_addressable(state), rows=rows, resumed_from=resumed_from)
    finally:
        ckpt.close()


def _restore_latest(ckpt, log: MetricsLog, init_fn: Callable, init_keys) -> tuple[Any, int, list[dict]] | None:
    """``(state, completed iterations, their metrics rows)`` of the latest checkpoint, with
    ``metrics.jsonl`` cut back to them; ``None`` (and an emptied ``metrics.jsonl``) when there is none."""
    if ckpt.latest_step() is None:
        log.truncate(0)
        return None
    state, meta = ckpt.restore(jax.eval_shape(init_fn, init_keys))
    done = int(meta["step"])
    return state, done, log.truncate(done)


class _NoCheckpoints:
    """The checkpointer of an in-memory run (``train_loop(run=None)``): keeps nothing."""

    def latest_step(self) -> None:
        return None

    def protect(self, steps) -> None:
        del steps

    def save(self, step: int, state, meta=None) -> None:
        del step, state, meta

    def close(self) -> None:
        pass


def _seed_keys(seed: int, seeds: int | None) -> jax.Array:
    if seeds is None:
        return jax.random.key(seed)
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    return jax.vmap(jax.random.key)(jnp.arange(seed, seed + seeds, dtype=jnp.uint32))


def _init_keys(seed_keys: jax.Array, seeds: int | None) -> jax.Array:
    fold = lambda k: jax.random.fold_in(k, 0xFFFFFFFF)  # noqa: E731
    return jax.vmap(fold)(seed_keys) if seeds else fold(seed_keys)


def restore_final(run: RunDir, init: Callable[[jax.Array], Any], seed: int, seeds: int | None = None,
                  step: int | Sequence[int] | None = None):
    """The state of a checkpoint of ``run`` (structure from ``init``), and its step.

    Args:
      run, init, seed, seeds: the run directory and the ``train_loop`` arguments it was trained with.
      step: ``None`` for the latest checkpoint; a checkpoint number; or, with ``seeds``, one
        number per seed (``[seeds]``), each seed's slice taken from its own checkpoint.

    Returns:
      ``(state, step)``: the state (leading seed axis with ``seeds``) and the checkpoint
      number (a list of them for a per-seed ``step``).

    Raises:
      vicjax.rundir.CheckpointError: a checkpoint is missing (no longer kept), corrupt or of
        another configuration.
    """
    seed_keys = _seed_keys(seed, seeds)
    init_fn = jax.vmap(init) if seeds else init
    init_keys = _init_keys(seed_keys, seeds)
    template = jax.eval_shape(init_fn, init_keys)
    per_seed = step is not None and not isinstance(step, (int, np.integer))
    if per_seed and (seeds is None or len(step) != seeds):
        raise ValueError(f"step: one checkpoint per seed needs seeds={len(step)}, got seeds={seeds}")
    wanted = sorted({int(s) for s in step}) if per_seed else [None if step is None else int(step)]
    ckpt = Checkpointer(run.checkpoint_path)
    try:
        restored = [ckpt.restore(template, s) for s in wanted]
    finally:
        ckpt.close()
    if not per_seed:
        state, meta = restored[0]
        return state, int(meta["step"])
    steps = [int(s) for s in step]
    which = [wanted.index(s) for s in steps]  # seed i's slice comes from restored[which[i]]
    state = jax.tree.map(lambda *xs: jnp.stack([xs[k][i] for i, k in enumerate(which)]), *[r[0] for r in restored])
    return state, steps


__all__ = ["LoopResult", "iteration_key", "reduce_metrics", "restore_final", "train_loop"]
