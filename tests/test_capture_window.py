"""``benchmarks/capture_window.py``'s bookkeeping (binned success with Wilson intervals, the
no-overlap window of a clearance scan) and its seated-clearance scan of the work-piece scenes
(native MuJoCo, no rollouts: ``MJXEnv.aim_error`` is tested in ``test_protocol.py``)."""

import numpy as np
import pytest

from _scripts import load_benchmark
from vicjax.sim import make_env
from vicjax.sim.gearset import PAPER_RESET_PLAY_DEG
from vicjax.stats import proportion_ci


@pytest.fixture(scope="module")
def cw():
    return load_benchmark("capture_window")


def test_binned_counts_each_value_once_with_wilson_intervals(cw):
    values = np.array([0.0, 0.1, 0.25, 0.3, 0.8, 2.5])
    success = np.array([1, 1, 0, 1, 0, 0], bool)
    rows = cw.binned(values, success, (0.25, 0.5, 1.0, float("inf")))
    assert [(r["lo"], r["hi"], r["successes"], r["trials"]) for r in rows] == [
        (0.0, 0.25, 2, 3), (0.25, 0.5, 1, 1), (0.5, 1.0, 0, 1), (1.0, float("inf"), 0, 1)]
    assert rows[0]["ci95"] == list(proportion_ci(2, 3)) and rows[0]["rate"] == 2 / 3
    assert sum(r["trials"] for r in rows) == len(values)
    # empty bins are left out; the first bin's lower edge is included only at `start`
    rows = cw.binned(np.array([-3.0, 0.5]), np.array([True, False]), (-2.0, -1.0, 0.0, 1.0), start=-3.0)
    assert [(r["lo"], r["hi"], r["trials"]) for r in rows] == [(-3.0, -2.0, 1), (0.0, 1.0, 1)]


def test_window_interpolates_the_clear_range_around_the_clearest_angle(cw):
    a = np.arange(-3.0, 3.01, 0.5)
    rows = [dict(angle_deg=float(x), min_distance_mm=1.0 - abs(x)) for x in a]  # clear for |a| < 1
    assert cw._window(rows) == [-1.0, 1.0]
    shifted = [dict(angle_deg=float(x), min_distance_mm=0.7 - abs(x - 1.0)) for x in a]  # clear on (0.3, 1.7)
    assert cw._window(shifted) == pytest.approx([0.3, 1.7], abs=1e-9)
    # a second clear range away from the clearest one is not joined to it
    two = [dict(angle_deg=float(x), min_distance_mm=(0.3 if x in (-2.0, 0.0) else -0.1) + (0.1 if x == 0 else 0))
           for x in a]
    lo, hi = cw._window(two)
    assert -0.5 < lo < 0.0 < hi < 0.5
    assert cw._window([dict(angle_deg=0.0, min_distance_mm=-0.1)]) is None


def test_seated_clearance_of_the_gear_scenes(cw):
    """Seated at ``q*``, ``mesh``'s box teeth clear each other only within a fraction of a degree of
    the mesh angle (the paper protocol's centre), ``square``'s socket within 1.5 deg of its shaft's
    faces: both far inside the reset's play, so the contact has to turn the free work piece."""
    angles = np.arange(-2.0, 2.001, 0.1)
    for task, (lo, hi) in (("mesh", (0.2, 0.5)), ("square", (1.2, 1.7))):
        env = make_env(task, T=1, protocol="paper")
        w = cw._window(cw.seated_clearance(env, angles))
        assert w is not None and lo < -w[0] < hi and lo < w[1] < hi, (task, w)
        assert max(abs(w[0]), abs(w[1])) < PAPER_RESET_PLAY_DEG
    assert cw.seated_clearance(make_env("peg", T=1), angles) == []


def test_tooth_windows_resize_mesh_teeth_in_a_copy(cw):
    """``tooth_windows`` at the scene's own tooth size (2.4 mm thick, tips at 22 mm) gives the window of
    the task's own model; thinner or shorter box teeth clear over a wider angle (2.0 mm with tips at
    21.5 mm: about +-2.2 deg), and the task's model is left as it was."""
    env = make_env("mesh", T=1, protocol="paper")
    m = env.task.mj_model
    size0, pos0 = m.geom_size.copy(), m.geom_pos.copy()
    angles = np.arange(-3.0, 3.001, 0.05)
    own, thin, short = cw.tooth_windows(env, [(2.4, 22.0), (2.0, 21.5), (2.4, 21.0)], angles)
    rows = cw.seated_clearance(env, angles)
    assert own["window_deg"] == pytest.approx(cw._window(rows), abs=1e-6)
    assert own["best_clearance_mm"] == pytest.approx(max(r["min_distance_mm"] for r in rows), abs=1e-3)
    assert 2.0 < thin["window_deg"][1] < 2.4 and 2.0 < -thin["window_deg"][0] < 2.4
    assert own["window_deg"][1] < short["window_deg"][1] < thin["window_deg"][1]
    assert (m.geom_size == size0).all() and (m.geom_pos == pos0).all()
    with pytest.raises(ValueError, match="tip radius beyond the root"):
        cw.tooth_windows(env, [(2.0, 17.0)], angles)
    with pytest.raises(ValueError, match="no box gear teeth"):
        cw.tooth_windows(make_env("square", T=1), [(2.0, 21.5)], angles)
