"""Small environments implementing the vicjax environment contract (``vicjax.envs.linear``)."""

from vicjax.envs.linear import LinearPointMass

__all__ = ["LinearPointMass"]
