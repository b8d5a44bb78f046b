"""Argument checks at the public API boundary (outside jit).

Public functions call these on their inputs before tracing, so a wrong shape or a
non-finite value gives an error that names the argument, instead of a shape error deep
inside XLA or a silent NaN. Under ``jax.jit``/``jax.vmap`` the values are tracers:
shapes are still checked, finiteness is skipped (it cannot be known at trace time).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_shape(name: str, x, shape: Sequence[int | str | None], dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check ``x.shape`` against ``shape``; symbolic entries (str) are bound in ``dims``.

    Args:
      name: the argument's name, used in the error message.
      x: an array (or tracer).
      shape: expected shape; an int must match exactly, a string names a dimension
        that must be consistent across calls sharing ``dims``, ``None`` matches anything.
      dims: symbol table, updated in place and returned.

    Raises:
      ValueError: naming ``name``, the expected and the actual shape.
    """
    dims = {} if dims is None else dims
    actual = tuple(np.shape(x))
    want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
    if len(actual) != len(shape):
        raise ValueError(f"{name}: expected an array of shape {want} ({len(shape)} dims), got shape {list(actual)}")
    for i, (a, s) in enumerate(zip(actual, shape)):
        if s is None:
            continue
        if isinstance(s, str):
            if s in dims and dims[s] != a:
                raise ValueError(
                    f"{name}: dimension {i} is {s}={a}, but {s}={dims[s]} from the other arguments "
                    f"(expected shape {want}, got {list(actual)})"
                )
            dims.setdefault(s, a)
        elif a != s:
            raise ValueError(f"{name}: expected shape {want}, got {list(actual)}")
    return dims


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` holds NaN or inf."""
    if not _is_concrete(x):
        return
    arr = np.asarray(x)
    if arr.dtype.kind not in "fc":
        return
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} non-finite value(s) (NaN or inf), first at index {idx}; "
            "fix or drop those samples before calling"
        )


def check_tree_finite(name: str, tree) -> None:
    """``check_finite`` on every leaf of a pytree, naming the leaf's path."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        check_finite(name + jax.tree_util.keystr(path), leaf)
