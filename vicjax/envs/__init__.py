"""Small environments implementing the environment contract :class:`vicjax.types.Env` (``vicjax.envs.linear``)."""

from vicjax.envs.linear import LinearPointMass

__all__ = ["LinearPointMass"]
