"""The native-MuJoCo baseline of ``benchmarks/bench_native_rollout.py`` rolls out what vicjax rolls out.

The benchmark's ratio (vicjax's rollouts against the same controller, policy and sensing written
with MuJoCo's Python bindings) means something only if both sides compute the same rollout: in
free motion float32 MJX and float64 MuJoCo follow the same smooth dynamics, so the state ``x`` of
the first control steps (before the peg touches the plate) agrees to 1e-4 in every entry.
"""

from __future__ import annotations

import numpy as np

from _scripts import load_benchmark


def _bench():
    return load_benchmark("bench_native_rollout")


def test_native_rollout_follows_vicjax_in_free_motion():
    bench = _bench()
    row = bench.measure("peg", trials=1, T=4, repeats=1)
    err = np.asarray(row["x_maxabs_per_step"])
    assert err.shape == (4,)
    assert row["first_contact_step"] == 4  # the four steps are free motion
    assert err.max() < 1e-4, err
    assert err[0] < 1e-6  # the same start state
    assert row["native_s"] > row["native_physics_s"] > 0
