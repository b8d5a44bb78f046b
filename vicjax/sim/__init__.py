"""The simulated world: the Sawyer-like arm, the gear-set tasks, MJX batched rollouts.

Modules, each importing only those above it:

- :mod:`vicjax.sim.tasks` registers tasks and loads them (:func:`load_task`).
- :mod:`vicjax.sim.build` writes the MJCF models of ``mjcf/`` (the arm and ``peg``).
- :mod:`vicjax.sim.gearset` the scenes of tasks 2-4 (``gear``, ``square``, ``mesh``); registers them.
- :mod:`vicjax.sim.env` the environment (:class:`MJXEnv`, :func:`make_env`), implementing
  :class:`vicjax.types.Env`.
- :mod:`vicjax.sim.scripted` hand-written strategies (press-and-search, kinematics-only
  way-points); registers the search ``"twist"`` of ``MJXEnv``.
- :mod:`vicjax.sim.rl` every task (and the linear test system) as a reinforcement-learning
  environment in brax's convention (:class:`RLEnv`, :func:`make_rl_env`).

Importing :mod:`vicjax.sim` (or any of its modules) registers every task and search.
"""

from vicjax.sim.tasks import TASKS, Task, TaskSpec, load_task, mjcf_dir, mjcf_path, register_task
from vicjax.sim import gearset as _gearset  # noqa: E402,F401  (registers gear, square, mesh)
from vicjax.sim.env import (  # noqa: E402
    IMPLS,
    PROTOCOLS,
    SEARCHES,
    Condition,
    MJXEnv,
    RolloutInfo,
    SearchStrategy,
    TrialState,
    Variation,
    make_env,
    register_search,
    resolve_impl,
)
from vicjax.sim import scripted as _scripted  # noqa: E402,F401  (registers the search "twist")
from vicjax.sim.rl import RLEnv, make_rl_env  # noqa: E402

__all__ = ["IMPLS", "PROTOCOLS", "SEARCHES", "TASKS", "Condition", "MJXEnv", "RLEnv", "RolloutInfo", "SearchStrategy", "Task", "TaskSpec",
           "TrialState", "Variation", "load_task", "make_env", "make_rl_env", "mjcf_dir", "mjcf_path", "register_search", "register_task", "resolve_impl"]
