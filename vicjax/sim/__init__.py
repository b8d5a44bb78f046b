"""The simulated world: the Sawyer-like arm, the gear-set tasks, MJX batched rollouts.

- :mod:`vicjax.sim.build` writes the MJCF models of ``mjcf/``.
- :mod:`vicjax.sim.tasks` registers tasks and loads them (:func:`load_task`).
"""

from vicjax.sim.tasks import TASKS, Task, TaskSpec, load_task, mjcf_dir, mjcf_path, register_task

__all__ = ["TASKS", "Task", "TaskSpec", "load_task", "mjcf_dir", "mjcf_path", "register_task"]
