"""The simulated world: the Sawyer-like arm, the gear-set tasks, MJX batched rollouts.

- :mod:`vicjax.sim.build` writes the MJCF models of ``mjcf/``.
- :mod:`vicjax.sim.tasks` registers tasks and loads them (:func:`load_task`).
- :mod:`vicjax.sim.gearset` builds and registers tasks 2-4 (``gear``, ``square``, ``mesh``).
- :mod:`vicjax.sim.env` the environment of the env/policy contract (:func:`make_env`).
- :mod:`vicjax.sim.scripted` hand-written strategies (spiral search, kinematics-only way-points).
"""

from vicjax.sim.tasks import TASKS, Task, TaskSpec, load_task, mjcf_dir, mjcf_path, register_task

# Tasks 2-4 of the gear set (gear, square, mesh) register themselves on import (issue #4).
from vicjax.sim import gearset as _gearset  # noqa: E402,F401

from vicjax.sim.env import Condition, MJXEnv, RolloutInfo, Variation, make_env  # noqa: E402

__all__ = ["TASKS", "Condition", "MJXEnv", "RolloutInfo", "Task", "TaskSpec", "Variation", "load_task",
           "make_env", "mjcf_dir", "mjcf_path", "register_task"]
