"""Shared test setup.

- vicjax is imported first, so its CPU XLA flags are in place before JAX starts.
- JAX's persistent compilation cache points at a folder outside the clone
  (``$VICJAX_CACHE_DIR`` or ``~/.cache/vicjax/jax``), so MJX programs compiled by one
  test run are reused by the next.
"""

from __future__ import annotations

import vicjax  # noqa: F401  (applies XLA flags before jax initialises)

import jax
import pytest

vicjax.enable_compilation_cache()


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types enabled."""
    with jax.enable_x64(True):
        yield
