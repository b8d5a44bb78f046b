"""The impure edges of a training run: run directories, metrics, checkpoints, statistics, plots.

Everything here touches files, clocks or matplotlib; the numerical core (``vicjax.mdgps``,
``vicjax.sim``, ...) never imports this module. ``orbax`` and ``matplotlib`` are imported
lazily, inside the functions that need them.

A run directory ``DIR/`` holds::

    config.json        the resolved configuration ({"vicjax_run": 1, "config": {...}, ...})
    metrics.jsonl      one JSON object per completed iteration (iteration 0, 1, ...)
    checkpoints/N/     orbax checkpoint of the state after N completed iterations (last k kept)
    plots/*.png        training curves and the paper's figures
    eval*.json         results of ``vicjax-eval``
    *.mp4              videos of ``vicjax-render``

Crash safety (``kill -9`` at any moment): iteration ``i`` first appends and fsyncs its
metrics line, then saves checkpoint ``i + 1`` (orbax writes into a temporary folder and
renames it when complete, so a checkpoint is either whole or absent). On ``--resume`` the
latest complete checkpoint ``n`` is restored and ``metrics.jsonl`` is cut back to its first
``n`` lines (iterations ``0 .. n-1``); a line of an iteration whose checkpoint never landed
is dropped and written again when that iteration is redone. Each iteration's PRNG key is
``fold_in(key(seed), iteration)``, so a resumed run computes exactly what an uninterrupted
one does.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import statistics
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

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


# --------------------------------------------------------------------------- JSON helpers


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` (dataclasses, NamedTuples, numpy/jax scalars and arrays) to plain JSON types.

    Non-finite floats become ``None`` (strict JSON has no NaN/inf).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return {k: to_jsonable(v) for k, v in zip(obj._fields, obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.ndarray, jax.Array)):
        arr = np.asarray(obj)
        if arr.dtype == np.bool_:
            return arr.tolist()
        if arr.ndim == 0:
            return to_jsonable(arr.item())
        return [to_jsonable(v) for v in arr]
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (temporary file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(to_jsonable(obj), f, indent=2, sort_keys=True, allow_nan=False)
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


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_diff(saved: Mapping, current: Mapping, ignore: Iterable[str] = (),
                added: Mapping[str, Any] | None = None) -> list[str]:
    """The settings that differ between two configurations, as ``"key: saved -> current"``.

    Nested mappings are compared leaf by leaf (keys joined with ``.``); top-level keys in
    ``ignore`` (and everything below them) are skipped. ``added`` maps flattened keys of
    settings introduced after ``saved`` may have been written to the value that reproduces
    the earlier behaviour: such a key absent from ``saved`` but present in ``current`` counts
    as that value (so a run saved before the setting existed still loads and resumes, unless
    the current value differs; configurations without the setting are unaffected).
    """
    ignore = set(ignore)
    added = dict(added or {})
    saved = {k: v for k, v in _flatten(saved).items() if k.split(".")[0] not in ignore}
    current = {k: v for k, v in _flatten(current).items() if k.split(".")[0] not in ignore}
    saved.update({k: v for k, v in added.items() if k not in saved and k in current})
    keys = sorted(set(saved) | set(current))
    missing = object()
    return [
        f"{k}: {saved.get(k, '<absent>')!r} -> {current.get(k, '<absent>')!r}"
        for k in keys
        if saved.get(k, missing) != current.get(k, missing)
    ]


def prepare_run_dir(
    path: str | os.PathLike,
    config: Mapping,
    *,
    resume: bool = False,
    force: bool = False,
    resume_may_change: Iterable[str] = (),
    added: Mapping[str, Any] | None = None,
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
      added: settings introduced after a saved configuration may have been written, with
        the values that reproduce the earlier behaviour (``config_diff``).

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
        diff = config_diff(saved, config, ignore=resume_may_change, added=added)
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
    JAX versions, the device and the process's ``XLA_FLAGS`` (e.g. whether GPU kernels were
    deterministic, ``vicjax._xla``). Only ``config`` is compared on ``--resume``."""
    import vicjax

    dev = jax.devices()[0]
    write_json_atomic(
        run.config_path,
        {"vicjax_run": RUN_FORMAT, "vicjax_version": vicjax.__version__, "jax_version": jax.__version__,
         "device": getattr(dev, "device_kind", dev.platform), "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "config": config},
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
    ``keep`` are kept, and every checkpoint carries a JSON record with a SHA-256 digest of
    the state, so a corrupt file is detected on restore, not trained on.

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
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True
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

    def save(self, step: int, state, meta: Mapping | None = None) -> None:
        """Save ``state`` as checkpoint ``step`` (blocks until it is on disk).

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

    def restore(self, template, step: int | None = None):
        """Restore checkpoint ``step`` (default: the latest) into the structure of ``template``.

        Args:
          template: a state (or ``jax.eval_shape`` of one) with the expected structure,
            shapes and dtypes.
          step: which checkpoint.

        Returns:
          ``(state, meta)``: the restored state and the checkpoint's JSON record.

        Raises:
          CheckpointError: no checkpoint, or it is corrupt, or its structure, shapes or
            dtypes differ from ``template`` (a checkpoint of another configuration or version).
        """
        ocp = self._ocp
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.path}; start the run afresh with --force")
        where = self.path / str(step)
        fix = (
            f"delete {where} to resume from the checkpoint before it"
            if len(self.steps()) > 1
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


# --------------------------------------------------------------------------- statistics


def proportion_ci(successes: int, trials: int, level: float = 0.95, method: str = "wilson") -> tuple[float, float]:
    """Two-sided confidence interval for a success probability from ``successes`` of ``trials``.

    Args:
      successes: number of successes ``k``, ``0 <= k <= n``.
      trials: number of trials ``n >= 1``.
      level: confidence level, e.g. 0.95.
      method: ``"wilson"`` (score interval: centre ``(k + z^2/2)/(n + z^2)``, half-width
        ``z sqrt(k(n-k)/n + z^2/4)/(n + z^2)``) or ``"clopper-pearson"`` (exact: the
        ``alpha/2`` and ``1 - alpha/2`` quantiles of Beta(k, n-k+1) and Beta(k+1, n-k),
        found by bisection on the binomial tail; never below the nominal coverage).

    Returns:
      ``(low, high)`` with ``0 <= low <= k/n <= high <= 1``.

    References:
      Wilson (1927), JASA 22:209. Clopper & Pearson (1934), Biometrika 26:404.
      Brown, Cai & DasGupta (2001), Statistical Science 16:101.
    """
    k, n = int(successes), int(trials)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    alpha = 1 - level
    if method == "wilson":
        z = statistics.NormalDist().inv_cdf(1 - alpha / 2)
        denom = n + z * z
        centre = (k + z * z / 2) / denom
        half = z * math.sqrt(k * (n - k) / n + z * z / 4) / denom
        return max(0.0, centre - half), min(1.0, centre + half)
    if method == "clopper-pearson":
        low = 0.0 if k == 0 else _bisect(lambda p: _binom_sf(k, n, p) - alpha / 2)
        high = 1.0 if k == n else _bisect(lambda p: alpha / 2 - _binom_cdf(k, n, p))
        return low, high
    raise ValueError(f"method must be 'wilson' or 'clopper-pearson', got {method!r}")


def _binom_pmf_log(i: int, n: int, p: float) -> float:
    return math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * math.log(p) + (n - i) * math.log1p(-p)


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P[X <= k] for X ~ Binomial(n, p), 0 < p < 1."""
    return min(1.0, sum(math.exp(_binom_pmf_log(i, n, p)) for i in range(0, k + 1)))


def _binom_sf(k: int, n: int, p: float) -> float:
    """P[X >= k] for X ~ Binomial(n, p), 0 < p < 1."""
    return min(1.0, sum(math.exp(_binom_pmf_log(i, n, p)) for i in range(k, n + 1)))


def _bisect(f: Callable[[float], float], lo: float = 0.0, hi: float = 1.0, iters: int = 100) -> float:
    """Root of an increasing ``f`` on (lo, hi) by bisection (to double precision)."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def success_summary(success, level: float = 0.95, method: str = "wilson") -> dict:
    """``{"success_rate", "successes", "trials", "ci95": [low, high], "ci_method"}`` of a bool array."""
    s = np.asarray(success, dtype=bool).reshape(-1)
    k, n = int(s.sum()), int(s.size)
    low, high = proportion_ci(k, n, level, method)
    return {"success_rate": k / n, "successes": k, "trials": n, "ci95": [low, high], "ci_method": method}


# --------------------------------------------------------------------------- the training loop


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


RUNAWAY_FACTOR: float = 10.0
"""``runaway_seeds``' default: an iteration whose mean sample cost exceeds this many times
the seed's median over its earlier iterations is flagged."""


def _earlier_median(c: np.ndarray, t: int, min_history: int) -> float | None:
    """Median of the finite ``c[:t]``, or ``None`` with fewer than ``min_history`` of them."""
    prev = c[:t][np.isfinite(c[:t])]
    return float(np.median(prev)) if prev.size >= min_history else None


def _is_runaway(c: np.ndarray, t: int, factor: float, min_history: int) -> float | None:
    """The earlier median when ``c[t]`` is a runaway (:func:`runaway_iterations`), else ``None``."""
    m = _earlier_median(c, t, min_history) if t >= min_history and np.isfinite(c[t]) else None
    return m if m is not None and m > 0 and c[t] > factor * m else None


def runaway_iterations(cost: Sequence[float], factor: float = RUNAWAY_FACTOR, min_history: int = 2) -> list[int]:
    """0-based iterations of one seed's ``[I]`` mean sample costs that cost more than
    ``factor`` times the median of the earlier ones (at least ``min_history`` of them).

    A runaway iteration (``benchmarks/README.md``, sessions 10 and 18: a C-step whose
    feedback gains grew too far, or a contact impulse that kicked the part off) costs tens
    to hundreds of times the seed's usual iteration; the next one usually recovers, but a run
    that ends on one keeps its controllers. Non-finite costs are never flagged (a NaN is the
    train step's own error) and do not enter the medians.
    """
    c = np.asarray(cost, dtype=float).reshape(-1)
    return [t for t in range(c.size) if _is_runaway(c, t, factor, min_history) is not None]


def runaway_seeds(rows: Sequence[Mapping], factor: float = RUNAWAY_FACTOR, min_history: int = 2) -> list[dict]:
    """The seeds whose last iteration in ``rows`` is a runaway (:func:`runaway_iterations`).

    Args:
      rows: metrics rows (``reduce_metrics``) in iteration order, each with ``cost_mean``
        (a scalar) or ``per_seed["cost_mean"]`` (``[S]``, runs of several seeds).
      factor, min_history: as :func:`runaway_iterations`.

    Returns:
      one ``{"iteration", "seed" (index in the seed axis, 0 for a single run), "cost",
      "median"}`` per flagged seed; empty when none is, or a row lacks its costs.
    """

    def costs(row):
        ps = row.get("per_seed") or {}
        v = ps.get("cost_mean", row.get("cost_mean"))
        return None if v is None else np.atleast_1d(np.asarray(v, dtype=float))

    series = [costs(r) for r in rows]
    if len(rows) <= min_history or any(c is None for c in series) or any(c.shape != series[-1].shape for c in series):
        return []
    series = np.stack(series)
    last = len(rows) - 1
    out = []
    for i in range(series.shape[1]):
        m = _is_runaway(series[:, i], last, factor, min_history)
        if m is not None:
            out.append({"iteration": int(rows[-1].get("iteration", last)), "seed": i, "cost": float(series[last, i]),
                        "median": m})
    return out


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
    run: RunDir,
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
) -> LoopResult:
    """Run (or resume) ``iterations`` iterations of ``state, metrics = step(state, key)`` in ``run``.

    Args:
      run: the prepared run directory.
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
      keep: checkpoints to keep.
      on_iteration: called with each new metrics row (for progress display).
      mesh: a ``jax.sharding.Mesh`` (``vicjax.sharding.mesh_for_batch``, ``--devices``) to
        split the seed axis (``seeds``) or else the condition axis of a ``TrainState`` over;
        ``None``: one device.

    Returns:
      A ``LoopResult``.
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    seed_keys = _seed_keys(seed, seeds)
    if seeds is None:
        init_fn, step_fn = init, step
    else:
        init_fn = jax.vmap(init)
        step_fn = jax.vmap(step) if step is not None else None
    if mesh is not None and step is not None:  # batch axes over the mesh's devices (vicjax.sharding)
        from vicjax import sharding

        init_fn, step_fn = (sharding.shard_seeds if seeds else sharding.shard_train_step)(init, step, mesh)
    if step_fn is None and iterations > 0:
        raise ValueError("step is None (nothing to learn) but iterations > 0")
    init_keys = _init_keys(seed_keys, seeds)
    log = MetricsLog(run.metrics_path)
    ckpt = Checkpointer(run.checkpoint_path, keep=keep)
    try:
        if resume and ckpt.latest_step() is not None:
            template = jax.eval_shape(init_fn, init_keys)
            state, meta = ckpt.restore(template)
            done = int(meta["step"])
            rows = log.truncate(done)
        else:
            if resume:
                log.truncate(0)
            state = init_fn(init_keys)
            done, rows = 0, []
            ckpt.save(0, state, {"iterations": 0})
        resumed_from = done
        for i in range(done, iterations):
            t0 = time.perf_counter()
            keys = (jax.vmap(iteration_key, in_axes=(0, None))(seed_keys, i) if seeds else iteration_key(seed_keys, i))
            state, metrics = step_fn(state, keys)
            metrics = jax.device_get(jax.block_until_ready(metrics))
            metrics = {k: v for k, v in metrics.items() if k not in ("iteration", "wall_s")}
            row = {"iteration": i, **reduce_metrics(metrics, seeds), "wall_s": time.perf_counter() - t0}
            log.append(row)
            ckpt.save(i + 1, state, {"iterations": i + 1})
            row = json.loads(json.dumps(to_jsonable(row)))
            rows.append(row)
            if on_iteration is not None:
                on_iteration(row)
        return LoopResult(state=state, rows=rows, resumed_from=resumed_from)
    finally:
        ckpt.close()


def _seed_keys(seed: int, seeds: int | None) -> jax.Array:
    if seeds is None:
        return jax.random.key(seed)
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    return jax.vmap(jax.random.key)(jnp.arange(seed, seed + seeds, dtype=jnp.uint32))


def _init_keys(seed_keys: jax.Array, seeds: int | None) -> jax.Array:
    fold = lambda k: jax.random.fold_in(k, 0xFFFFFFFF)  # noqa: E731
    return jax.vmap(fold)(seed_keys) if seeds else fold(seed_keys)


def restore_final(run: RunDir, init: Callable[[jax.Array], Any], seed: int, seeds: int | None = None):
    """The state of the latest checkpoint of ``run`` (structure from ``init``), and its step."""
    seed_keys = _seed_keys(seed, seeds)
    init_fn = jax.vmap(init) if seeds else init
    init_keys = _init_keys(seed_keys, seeds)
    ckpt = Checkpointer(run.checkpoint_path)
    try:
        state, meta = ckpt.restore(jax.eval_shape(init_fn, init_keys))
    finally:
        ckpt.close()
    return state, int(meta["step"])


# --------------------------------------------------------------------------- plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_training(rows: Sequence[Mapping], path: str | os.PathLike) -> Path:
    """Cost (mean over the iteration's rollouts) and sample success rate per iteration, one PNG."""
    plt = _pyplot()
    it = [r["iteration"] for r in rows]
    cost = [np.nan if r.get("cost_mean") is None else r["cost_mean"] for r in rows]
    succ = [np.nan if r.get("success_rate") is None else r["success_rate"] for r in rows]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    a0.plot(it, cost, "o-")
    a0.set_ylabel("cost (mean of rollouts)")
    a0.grid(alpha=0.3)
    a1.plot(it, succ, "o-", color="C2")
    a1.set_ylim(-0.05, 1.05)
    a1.set_ylabel("success rate of rollouts")
    a1.set_xlabel("iteration")
    a1.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def policy_action_stats(policy_fn: Callable, params, x: jax.Array, ft: jax.Array, dU: int) -> tuple[jax.Array, jax.Array]:
    """Mean and variance of a policy's action along one rollout.

    Under the environment contract ``u = policy_fn(params, x_t, ft_t, t, eps_t)`` is affine
    in ``eps_t`` (``mean + L eps``), so the mean is the action at ``eps = 0`` and the
    covariance is ``J J'`` with ``J = du/deps``.

    Args:
      policy_fn: the policy function of the environment contract.
      params: its parameters.
      x: ``[T, dX]`` states of the rollout.
      ft: ``[T, 6]`` F/T readings of the rollout.
      dU: action size.

    Returns:
      ``(mean [T, dU], var [T, dU])``.
    """
    T = x.shape[0]
    zero = jnp.zeros((dU,), x.dtype)

    def one(xt, ftt, t):
        f = lambda e: policy_fn(params, xt, ftt, t, e)  # noqa: E731
        J = jax.jacfwd(f)(zero)
        return f(zero), jnp.sum(J * J, axis=1)

    return jax.jit(jax.vmap(one))(x, ft, jnp.arange(T, dtype=jnp.int32))


def plot_policy_action(
    mean, var, dt: float, path: str | os.PathLike, labels: Sequence[str] | None = None, title: str | None = None
) -> Path:
    """The paper's figure "policy_action": each action dimension's mean over time, with +-1 std bars.

    Args:
      mean: ``[T, dU]`` action means of one successful rollout.
      var: ``[T, dU]`` action variances.
      dt: control period (s).
      path: PNG to write.
      labels: ``dU`` names (e.g. ``Fx [N]``).
    """
    plt = _pyplot()
    mean, var = np.asarray(mean), np.asarray(var)
    T, dU = mean.shape
    labels = list(labels) if labels is not None else [f"u{i}" for i in range(dU)]
    t = np.arange(T) * dt
    cols = 2 if dU > 3 else 1
    rows = math.ceil(dU / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 1.8 * rows + 0.6), sharex=True, squeeze=False)
    for j in range(rows * cols):
        ax = axes[j % rows, j // rows]
        if j >= dU:
            ax.axis("off")
            continue
        ax.errorbar(t, mean[:, j], yerr=np.sqrt(np.maximum(var[:, j], 0)), fmt="-", lw=1, elinewidth=0.6, capsize=0)
        ax.set_ylabel(labels[j])
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title or "policy action: mean and standard deviation")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_ftdata(ft, dt: float, path: str | os.PathLike, title: str | None = None) -> Path:
    """The paper's figure "ftdata": the 6-axis force/torque trace of one insertion.

    Args:
      ft: ``[T, 6]`` readings ``[Fx, Fy, Fz, Tx, Ty, Tz]`` (N, N m).
      dt: control period (s).
      path: PNG to write.
    """
    plt = _pyplot()
    ft = np.asarray(ft)
    t = np.arange(ft.shape[0]) * dt
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(6, 4.5), sharex=True)
    for j, n in enumerate("xyz"):
        a0.plot(t, ft[:, j], label=f"F{n}")
        a1.plot(t, ft[:, 3 + j], label=f"T{n}")
    a0.set_ylabel("force [N]")
    a1.set_ylabel("torque [N m]")
    a1.set_xlabel("time [s]")
    for a in (a0, a1):
        a.legend(loc="upper right", ncol=3, fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle(title or "force/torque during insertion")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = [
    "CheckpointError",
    "Checkpointer",
    "LoopResult",
    "MetricsLog",
    "RunDir",
    "RunError",
    "config_diff",
    "iteration_key",
    "plot_ftdata",
    "plot_policy_action",
    "plot_training",
    "policy_action_stats",
    "prepare_run_dir",
    "proportion_ci",
    "runaway_iterations",
    "runaway_seeds",
    "reduce_metrics",
    "restore_final",
    "success_summary",
    "to_jsonable",
    "train_loop",
    "tree_digest",
    "write_json_atomic",
]
