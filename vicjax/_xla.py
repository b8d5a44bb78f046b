"""XLA flags that vicjax applies before JAX starts its backends.

MJX on the CPU is only usable with XLA:CPU's fusion emitters off: with them on, a
7-link kinematic chain steps ~300x slower and compiles ~2x slower (measured with
JAX 0.10.2 on a 2-core x86-64 CPU). The flag is CPU-only, so it is harmless on GPU
backends.

The flags are merged into the user's ``XLA_FLAGS`` (a flag the user set explicitly
wins). Set ``VICJAX_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` untouched.

XLA aborts the process on an unknown flag, and jaxlib 0.11 no longer knows the fusion
flag (``Unknown flag in XLA_FLAGS`` with jaxlib 0.11.2), so it is only added for the
jaxlib releases known to accept it (:data:`FLAG_JAXLIB_MAX`).

jaxlib 0.10 has two CPU hangs in its linear-algebra kernels (stacks read with gdb):
XLA's intra-op thread pool deadlocks when, on a machine with few cores, both its
threads sit in batched Cholesky calls waiting on each other; and SciPy's OpenBLAS (which
jaxlib's CPU LAPACK kernels call) deadlocks when called from several XLA threads. So on
CPUs with at most :data:`SMALL_CPU_CORES` cores vicjax also adds
``--xla_cpu_multi_thread_eigen=false`` (costs up to ~2x on a 2-core CPU), and it sets
``OPENBLAS_NUM_THREADS=1`` unless the user set it (only effective if NumPy/SciPy were not
loaded yet). :mod:`vicjax._lapack` handles the batched LAPACK calls themselves.

On GPUs XLA's default kernels are not run-to-run reproducible (atomic reductions: two
processes training the same `peg` job with the same seed on an H100 reached mean sample
costs of 1.35 and 1.82 by iteration 2). vicjax therefore adds
``--xla_gpu_deterministic_ops=true`` (:data:`GPU_FLAGS`; XLA:CPU ignores it), for the
jaxlib releases known to accept it (:data:`GPU_FLAG_JAXLIB`); with it two processes give
bit-identical results over four chained training iterations (H100). It costs ~25%
of the GPU train step (`peg`, H100: 4.44-4.71 s against 3.63-3.94 s per step). Set
``VICJAX_GPU_DETERMINISTIC=0`` to trade that for XLA's faster non-deterministic kernels.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FLAGS: dict[str, str] = {"--xla_cpu_use_fusion_emitters": "false"}

#: Added on CPUs with at most SMALL_CPU_CORES cores (the thread-pool deadlock).
SMALL_CPU_FLAGS: dict[str, str] = {"--xla_cpu_multi_thread_eigen": "false"}
SMALL_CPU_CORES: int = 4


def cpu_flags(cores: int | None = None) -> dict[str, str]:
    """The flags vicjax adds for a machine with ``cores`` cores (default: this one)."""
    if cores is None:
        cores = os.cpu_count() or 1
    return {**CPU_FLAGS, **(SMALL_CPU_FLAGS if cores <= SMALL_CPU_CORES else {})}

#: Newest (major, minor) jaxlib release whose XLA accepts :data:`CPU_FLAGS`.
FLAG_JAXLIB_MAX: tuple[int, int] = (0, 10)

#: Reproducible GPU kernels (no atomics); only read by XLA's GPU backends.
GPU_FLAGS: dict[str, str] = {"--xla_gpu_deterministic_ops": "true"}

#: (oldest, newest) (major, minor) jaxlib releases whose XLA was seen to accept :data:`GPU_FLAGS`
#: (0.10.2 on the CPU, 0.11.2 on the GPU machine); outside it they are not added, since XLA
#: aborts on a flag it does not know.
GPU_FLAG_JAXLIB: tuple[tuple[int, int], tuple[int, int]] = ((0, 10), (0, 11))


def jaxlib_version() -> tuple[int, int] | None:
    """(major, minor) of the installed jaxlib, read without importing it; None if unknown."""
    from importlib import metadata

    try:
        parts = metadata.version("jaxlib").split(".")
        return int(parts[0]), int(parts[1])
    except Exception:
        return None


def flags_supported(version: tuple[int, int] | None = None) -> bool:
    """Whether the installed (or given) jaxlib accepts :data:`CPU_FLAGS`."""
    version = jaxlib_version() if version is None else version
    return version is not None and version <= FLAG_JAXLIB_MAX


def gpu_flags_supported(version: tuple[int, int] | None = None) -> bool:
    """Whether the installed (or given) jaxlib is known to accept :data:`GPU_FLAGS`."""
    version = jaxlib_version() if version is None else version
    return version is not None and GPU_FLAG_JAXLIB[0] <= version <= GPU_FLAG_JAXLIB[1]


def wanted_flags(version: tuple[int, int] | None = None, cores: int | None = None,
                 gpu_deterministic: bool = True) -> dict[str, str]:
    """Every flag vicjax would add for this jaxlib ``version`` and CPU ``cores`` (default: this machine's)."""
    out: dict[str, str] = {}
    if flags_supported(version):
        out.update(cpu_flags(cores))
    if gpu_deterministic and gpu_flags_supported(version):
        out.update(GPU_FLAGS)
    return out


def merged_xla_flags(current: str | None, extra: dict[str, str] = CPU_FLAGS) -> str:
    """Return ``current`` XLA_FLAGS with each flag of ``extra`` added unless already set.

    >>> merged_xla_flags("--foo=1")
    '--foo=1 --xla_cpu_use_fusion_emitters=false'
    >>> merged_xla_flags("--xla_cpu_use_fusion_emitters=true")
    '--xla_cpu_use_fusion_emitters=true'
    """
    parts = (current or "").split()
    present = {p.split("=", 1)[0] for p in parts}
    for name, value in extra.items():
        if name not in present:
            parts.append(f"{name}={value}")
    return " ".join(parts)


def _backends_started() -> bool:
    """True when jax is imported and has already initialised a backend."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved
        return False


def apply() -> None:
    """Merge vicjax's CPU and GPU flags into ``os.environ['XLA_FLAGS']`` (idempotent)."""
    if os.environ.get("VICJAX_KEEP_XLA_FLAGS", "") not in ("", "0"):
        return
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    deterministic = os.environ.get("VICJAX_GPU_DETERMINISTIC", "1").strip().lower() not in ("0", "false", "no", "off")
    extra = wanted_flags(gpu_deterministic=deterministic)
    if not extra:
        return
    new = merged_xla_flags(os.environ.get("XLA_FLAGS"), extra)
    if new == os.environ.get("XLA_FLAGS", ""):
        return
    if _backends_started():
        added = sorted(set(new.split()) - set(os.environ.get("XLA_FLAGS", "").split()))
        why = ("MJX will be very slow on the CPU. " if any("fusion_emitters" in a for a in added)
               else "GPU runs will not be bit-reproducible. ")
        warnings.warn(
            f"vicjax was imported after JAX had started its backends, so XLA_FLAGS {' '.join(added)} "
            f"could not take effect; {why}Import vicjax before running any JAX computation, or "
            "export XLA_FLAGS yourself.",
            RuntimeWarning,
            stacklevel=3,
        )
    os.environ["XLA_FLAGS"] = new
