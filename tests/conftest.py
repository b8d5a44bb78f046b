"""Shared test setup.

- vicjax is imported first, so its CPU XLA flags are in place before JAX starts.
- JAX's persistent compilation cache points at a folder outside the clone
  (``$VICJAX_CACHE_DIR`` or ``~/.cache/vicjax/jax``), so MJX programs compiled by one
  test run are reused by the next.
- The longest files run first (:data:`LONGEST_FIRST`): with ``-n 2 --dist loadfile`` each
  file goes whole to one worker, in collection order, so a long file collected late runs
  alone at the end while the other worker idles.
"""

from __future__ import annotations

import vicjax  # noqa: F401  (applies XLA flags before jax initialises)

import jax
import pytest

vicjax.enable_compilation_cache()

#: Test files (paths from the repository root) by their time in the README's test command from
#: an empty compilation cache, longest first (the 2-core CI CPU, session 27; benchmarks/README.md).
#: Every other file keeps its place after these. An out-of-date entry only costs balance.
LONGEST_FIRST = (
    "tests/test_experiments_peg.py",
    "tests/test_mdgps.py",
    "tests/test_sim.py",
    "tests/test_cli.py",
    "tests/test_gearset.py",
    "tests/test_experiments.py",
    "notebooks/04_generalisation.ipynb",
    "tests/test_sharding.py",
    "notebooks/01_quickstart.ipynb",
    "tests/test_newton.py",
)


def pytest_collection_modifyitems(config, items):
    """Order the collected items longest file first (a stable sort: within a file, and among
    the files not in :data:`LONGEST_FIRST`, the collection order stays)."""
    rank = {f: i for i, f in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX types enabled."""
    with jax.enable_x64(True):
        yield
