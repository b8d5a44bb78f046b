"""Shared test setup.

- vicjax is imported first, so its CPU XLA flags are in place before JAX starts.
- JAX's persistent compilation cache points at a folder outside the clone
  (``$VICJAX_CACHE_DIR`` or ``~/.cache/vicjax/jax``), so MJX programs compiled by one
  test run are reused by the next.
- The longest files run first (:data:`LONGEST_FIRST`): with ``-n 2 --dist loadfile`` each
  file goes whole to one worker, in collection order (``--no-loadscope-reorder`` in
  ``pyproject.toml``: xdist would otherwise order the files by their number of tests), so a
  long file handed out late runs alone at the end while the other worker idles.
"""

from __future__ import annotations

import vicjax  # noqa: F401  (applies XLA flags before jax initialises)

import jax
import pytest

vicjax.enable_compilation_cache()

#: Test files (paths from the repository root) by their time in the README's test command from
#: an empty compilation cache, longest first (sums of their tests' setup + call times with two
#: workers on the 2-core CI CPU).
#: Every other file keeps its place after these. An out-of-date entry only costs balance.
LONGEST_FIRST = (
    "tests/test_experiments_peg.py",  # 294 s
    "tests/test_mdgps.py",  # 270 s
    "tests/test_sim.py",  # 189 s
    "tests/test_rl.py",  # 150 s (one worker)
    "tests/test_multiprocess.py",  # 139 s (alone, warm cache)
    "tests/test_gearset.py",  # 131 s
    "tests/test_cli.py",  # 116 s
    "tests/test_experiments.py",  # 111 s
    "tests/test_sharding.py",  # 103 s
    "tests/test_ilqg.py",  # 94 s
    "notebooks/04_generalisation.ipynb",  # 86 s
    "notebooks/01_quickstart.ipynb",  # 56 s
    "tests/test_dynamics.py",  # 46 s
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
