"""Run directories: ``config.json``, ``metrics.jsonl``, checkpoints, atomic JSON.

A run directory ``DIR/`` holds::

    config.json        the resolved configuration ({"vicjax_run": 1, "config": {...}, ...})
    metrics.jsonl      one JSON object per completed iteration (iteration 0, 1, ...)
    checkpoints/N/     orbax checkpoint of the state after N completed iterations (the last k kept, and
                       each seed's best iteration: ``vicjax.run.train_loop``)
    plots/*.png        training curves and the paper's figures (``vicjax.plots``)
    eval*.json         results of ``vicjax-eval``
    *.mp4              videos of ``vicjax-render``

Crash safety (``kill -9`` at any moment): ``vicjax.run.train_loop`` first appends and
fsyncs an iteration's metrics line, then saves its checkpoint (orbax writes into a
temporary folder and renames it when complete, so a checkpoint is either whole or absent).
On ``--resume`` the latest complete checkpoint ``n`` is restored and ``metrics.jsonl`` is
cut back to its first ``n`` lines (``MetricsLog.truncate``). ``orbax`` is imported lazily,
by ``Checkpointer``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import vicjax
from vicjax.config import config_diff, to_jsonable

RUN_FORMAT = 1
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
PLOTS_DIR = "plots"
# Files and folders a run writes; ``--force`` removes only these, never anything else.
RUN_ARTIFACTS = (CONFIG_FILE, METRICS_FILE, CHECKPOINT_DIR, PLOTS_DIR)
RUN_ARTIFACT_GLOBS = ("eval*.json", "*.mp4", "*.png")


class RunError(RuntimeError):
    """A run directory, its configuration or its metrics cannot be used as asked."""


class CheckpointError(RunError):
    """A checkpoint is missing, corrupt or incompatible with the current configuration."""


# --------------------------------------------------------------------------- JSON


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: str | os.PathLike, obj: Any, *, sort_keys: bool = True) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (temporary file, fsync, rename): a kill during
    the write leaves the previous file. Keys are sorted unless ``sort_keys=False`` (then they keep
    the order of ``obj``'s dicts)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(to_jsonable(obj), f, indent=2, sort_keys=sort_keys, allow_nan=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


# --------------------------------------------------------------------------- run directory


@dataclasses.dataclass(frozen=True)
class RunDir:
    """A run directory; see the module docstring for its layout.

    Attributes:
      path: the directory.
    """

    path: Path

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT_DIR

    @property
    def plots_path(self) -> Path:
        return self.path / PLOTS_DIR

    def is_run(self) -> bool:
        """Whether the directory holds a vicjax run (a ``config.json`` of ours)."""
        return self.config_path.is_file()

    def read_config(self) -> dict:
        """The saved resolved configuration (the ``"config"`` object of ``config.json``).

        Raises:
          RunError: no run here, or ``config.json`` is not one of ours.
        """
        if not self.is_run():
            raise RunError(f"{self.path} holds no vicjax run (no {CONFIG_FILE}); train one with vicjax-train --out {self.path}")
        try:
            doc = json.loads(self.config_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise RunError(f"{self.config_path} is unreadable ({e}); delete the run directory or pass --force") from e
        if not isinstance(doc, dict) or doc.get("vicjax_run") != RUN_FORMAT or "config" not in doc:
            raise RunError(
                f"{self.config_path} is not a vicjax run configuration (format {RUN_FORMAT}); "
                "use another --out or pass --force"
            )
        return doc["config"]


def _unknown_entries(path: Path) -> list[str]:
    known = set(RUN_ARTIFACTS)
    out = []
    for p in sorted(path.iterdir()):
        if p.name in known or any(p.match(g) for g in RUN_ARTIFACT_GLOBS) or p.name.endswith(".tmp"):
            continue
        out.append(p.name)
    return out


def _remove_artifacts(path: Path) -> None:
    for name in RUN_ARTIFACTS:
        p = path / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    for g in RUN_ARTIFACT_GLOBS + ("*.tmp",):
        for p in path.glob(g):
            if p.is_file():
                p.unlink()


def prepare_run_dir(
    path: str | os.PathLike,
    config: Mapping,
    *,
    resume: bool = False,
    force: bool = False,
    resume_may_change: Iterable[str] = (),
) -> RunDir:
    """Open ``path`` for a new run, or for resuming the run it holds, and save the configuration.

    Args:
      path: the run directory (created if absent).
      config: the resolved configuration, a JSON-able mapping.
      resume: continue the run in ``path``; its saved configuration must equal ``config``
        except for the keys in ``resume_may_change`` (e.g. the iteration count).
      force: start afresh, deleting the previous run's files in ``path`` (only files a run
        writes; anything else is left alone).
      resume_may_change: configuration keys that may differ on resume.

    Returns:
      The ``RunDir``.

    Raises:
      RunError: ``path`` holds another run or unknown files (without ``force``), there is
        nothing to resume, or the configuration differs from the saved one.
    """
    if resume and force:
        raise RunError("--resume and --force contradict each other: --resume continues the run, --force deletes it")
    run = RunDir(Path(path))
    config = to_jsonable(dict(config))
    if run.path.exists() and not run.path.is_dir():
        raise RunError(f"{run.path} exists and is not a directory; choose another --out")
    if resume:
        saved = run.read_config()
        diff = config_diff(saved, config, ignore=resume_may_change)
        if diff:
            raise RunError(
                f"cannot resume {run.path}: its configuration ({run.config_path}) differs from this one in "
                + "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else "")
                + ". Resume with the same options, or start a new run (another --out, or --force to overwrite)"
            )
        if saved != config:  # only keys allowed to change differ: record the new values
            _write_config(run, config)
        return run
    if run.path.is_dir() and any(run.path.iterdir()):
        if not force:
            if run.is_run():
                raise RunError(
                    f"{run.path} already holds a run ({run.config_path}); pass --resume to continue it, "
                    "--force to overwrite it, or choose another --out"
                )
            raise RunError(
                f"{run.path} is not empty and holds no vicjax run (found: {', '.join(_unknown_entries(run.path)[:5])}); "
                "choose another --out, or pass --force to write the run there anyway"
            )
        _remove_artifacts(run.path)
    run.path.mkdir(parents=True, exist_ok=True)
    _write_config(run, config)
    return run


def _write_config(run: RunDir, config: Mapping) -> None:
    """``config.json``: the configuration, and what the numbers depend on besides it: the vicjax and
    JAX versions, the device, the devices and JAX processes of the job, and this process's ``XLA_FLAGS`` (e.g. whether GPU kernels were
    deterministic, ``vicjax._xla``). Only ``config`` is compared on ``--resume``."""
    dev = jax.devices()[0]
    write_json_atomic(
        run.config_path,
        {"vicjax_run": RUN_FORMAT, "vicjax_version": vicjax.__version__, "jax_version": jax.__version__,
         "device": getattr(dev, "device_kind", dev.platform), "devices": jax.device_count(),
         "processes": jax.process_count(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "config": config},
    )


# --------------------------------------------------------------------------- metrics.jsonl


class MetricsLog:
    """Append-only ``metrics.jsonl``: one JSON object per completed iteration.

    Each ``append`` writes one whole line, flushes and fsyncs, so a line is on disk before
    the iteration's checkpoint is saved. ``truncate(n)`` (used on resume) keeps exactly the
    lines of iterations ``0 .. n-1``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def read(self) -> list[dict]:
        """All complete lines, parsed. A torn last line (a crash mid-write) is skipped.

        Raises:
          RunError: a line other than the last is not valid JSON.
        """
        if not self.path.exists():
            return []
        lines = self.path.read_text().split("\n")
        rows = []
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                if i == len(lines) - 1:  # torn final line without newline: the crash case
                    break
                raise RunError(f"{self.path}: line {i + 1} is not valid JSON ({e})") from e
        return rows

    def append(self, row: Mapping) -> None:
        """Append ``row`` as one line and fsync it."""
        line = json.dumps(to_jsonable(dict(row)), sort_keys=False, allow_nan=False)
        with open(self.path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def truncate(self, n: int) -> list[dict]:
        """Keep the lines of iterations ``0 .. n-1``, drop the rest; atomically. Returns the kept rows.

        Raises:
          RunError: fewer than ``n`` iterations are on file, or they are not ``0 .. n-1`` in order.
        """
        rows = self.read()
        kept = [r for r in rows if isinstance(r.get("iteration"), int) and r["iteration"] < n]
        if [r["iteration"] for r in kept] != list(range(n)):
            raise RunError(
                f"{self.path} holds iterations {[r.get('iteration') for r in rows]} but the checkpoint has {n} "
                "completed iterations; the run directory was altered by hand. Start afresh with --force"
            )
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            for r in kept:
                f.write(json.dumps(r, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        _fsync_dir(self.path.parent)
        return kept


# --------------------------------------------------------------------------- checkpoints


def _is_prng_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree):
    """Typed PRNG keys -> their uint32 key data (orbax stores plain arrays)."""

    def conv(x):
        if not _is_prng_key(x):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.eval_shape(jax.random.key_data, x)
        return jax.random.key_data(x)

    return jax.tree.map(conv, tree)


def _from_storable(stored, template):
    def back(s, t):
        if _is_prng_key(t):
            return jax.random.wrap_key_data(s, impl=t.dtype._impl)
        return s

    return jax.tree.map(back, stored, template)


def tree_digest(tree) -> str:
    """SHA-256 over the bytes, shapes and dtypes of every leaf of ``tree`` (order of flattening)."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(_to_storable(tree))[0]:
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(jax.tree_util.keystr(path).encode())
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _tree_signature(tree) -> list[str]:
    return [
        f"{jax.tree_util.keystr(p)}: {np.dtype(x.dtype).name}{list(np.shape(x))}"
        for p, x in jax.tree_util.tree_flatten_with_path(_to_storable(tree))[0]
    ]


class Checkpointer:
    """Orbax checkpoints of an arbitrary pytree state, keyed by the number of completed iterations.

    Saves are synchronous and atomic (orbax renames a finished temporary folder), the last
    ``keep`` are kept and so are the ones named by :meth:`protect` (``vicjax.run.train_loop``
    protects each seed's best iteration), and every checkpoint carries a JSON record with a SHA-256 digest of
    the state, so a corrupt file is detected on restore, not trained on. In a job of several
    JAX processes a ``Checkpointer`` belongs to one process (process 0 in
    ``vicjax.run.train_loop``), which saves whole host copies (``vicjax.sharding.fully_addressable``)
    without waiting for the others.

    Args:
      path: the checkpoint folder (``DIR/checkpoints``).
      keep: how many of the latest checkpoints to keep.
    """

    def __init__(self, path: str | os.PathLike, keep: int = 3):
        import orbax.checkpoint as ocp

        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self._ocp = ocp
        self.path = Path(path).absolute()
        self.keep = keep
        self._protected: frozenset[int] = frozenset()
        multi = {}
        if jax.process_count() > 1:  # several processes: this one checkpoints alone (no barrier with the others)
            multi["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=jax.process_index(), active_processes={jax.process_index()})
        options = ocp.CheckpointManagerOptions(  # every checkpoint is kept by orbax; save() prunes
            max_to_keep=None, create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True, **multi
        )
        self._manager = ocp.CheckpointManager(self.path, options=options, item_names=("state", "meta"))

    def steps(self) -> list[int]:
        """The steps (completed iterations) of the complete checkpoints on disk, ascending."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or ``None`` when there is none."""
        steps = self.steps()
        return steps[-1] if steps else None

    def protect(self, steps) -> None:
        """Keep checkpoints ``steps`` (an iterable of ints) besides the latest ``keep`` from the next
        :meth:`save` on; this replaces the previously protected steps."""
        self._protected = frozenset(int(s) for s in steps)

    def save(self, step: int, state, meta: Mapping | None = None) -> None:
        """Save ``state`` as checkpoint ``step`` (blocks until it is on disk), then delete the
        checkpoints that are neither among the latest ``keep`` nor protected (:meth:`protect`).

        Raises:
          CheckpointError: checkpoint ``step`` exists already.
        """
        ocp = self._ocp
        if step in self.steps():
            raise CheckpointError(f"checkpoint {self.path / str(step)} exists already; refusing to overwrite it")
        # orbax gets host (NumPy) copies: one device-to-host transfer, no sharding metadata
        host = jax.tree.map(np.asarray, jax.device_get(_to_storable(state)))
        record = {"step": int(step), "digest": tree_digest(state), "signature": _tree_signature(state), **(meta or {})}
        self._manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(host), meta=ocp.args.JsonSave(to_jsonable(record))),
        )
        self._manager.wait_until_finished()
        steps = self.steps()
        for old in steps[:-self.keep]:
            if old not in self._protected:
                self._manager.delete(old)

    def restore(self, template, step: int | None = None):
        """Restore checkpoint ``step`` (default: the latest) into the structure of ``template``.

        Args:
          template: a state (or ``jax.eval_shape`` of one) with the expected structure,
            shapes and dtypes.
          step: which checkpoint.

        Returns:
          ``(state, meta)``: the restored state and the checkpoint's JSON record.

        Raises:
          CheckpointError: no checkpoint, ``step`` is not on disk, or it is corrupt, or its
            structure, shapes or dtypes differ from ``template`` (a checkpoint of another
            configuration or version).
        """
        ocp = self._ocp
        kept = self.steps()
        step = (kept[-1] if kept else None) if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.path}; start the run afresh with --force")
        where = self.path / str(step)
        if step not in kept:
            raise CheckpointError(f"checkpoint {where} is not kept (kept: {kept}); a run keeps its latest --keep "
                                  "checkpoints and each seed's best iteration")
        fix = (
            f"delete {where} to resume from the checkpoint before it"
            if len(kept) > 1
            else "start afresh with --force"
        )
        try:
            meta = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many types for unreadable files
            raise CheckpointError(f"checkpoint {where} is corrupt or unreadable ({type(e).__name__}: {str(e)[:300]}); {fix}") from e
        want = _tree_signature(template)
        if meta.get("signature") != want:
            have = meta.get("signature") or []
            diff = [f"{a!s} vs {b!s}" for a, b in zip(have, want) if a != b][:3]
            raise CheckpointError(
                f"checkpoint {where} does not fit this configuration: it holds {len(have)} arrays, this run "
                f"expects {len(want)}" + (f"; first differences (saved vs expected): {'; '.join(diff)}" if diff else "")
                + ". It was written by another configuration or vicjax version: resume with the options it was "
                "trained with, or start afresh with --force"
            )
        abstract = jax.tree.map(lambda x: np.empty(np.shape(x), x.dtype), _to_storable(template))
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
        except Exception as e:
            raise CheckpointError(f"checkpoint {where} is corrupt or unreadable ({type(e).__name__}: {str(e)[:300]}); {fix}") from e
        restored = jax.tree.unflatten(jax.tree.structure(template), [jnp.asarray(x) for x in jax.tree.leaves(restored)])
        state = _from_storable(restored, template)
        if tree_digest(state) != meta.get("digest"):
            raise CheckpointError(f"checkpoint {where} is corrupt (its data does not match the digest saved with it); {fix}")
        return state, meta

    def close(self) -> None:
        """Wait for pending saves and release the checkpoint manager."""
        self._manager.close()


__all__ = ["CONFIG_FILE", "CHECKPOINT_DIR", "CheckpointError", "Checkpointer", "METRICS_FILE", "MetricsLog", "PLOTS_DIR",
           "RUN_FORMAT", "RunDir", "RunError", "prepare_run_dir", "tree_digest", "write_json_atomic"]
