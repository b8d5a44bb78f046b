"""vicjax: reinforcement learning on a variable impedance controller, in JAX.

A JAX/MJX reproduction of Luo et al., "Reinforcement Learning on Variable Impedance
Controller for High-Precision Robotic Assembly" (ICRA 2019).

Importing vicjax merges ``--xla_cpu_use_fusion_emitters=false`` into ``XLA_FLAGS``
before JAX starts (MJX is ~300x faster on the CPU with it); set
``VICJAX_KEEP_XLA_FLAGS=1`` to opt out.
"""

from vicjax import _xla

_xla.apply()

from vicjax import _lapack  # noqa: E402

_lapack.apply()

from vicjax._cache import enable_compilation_cache  # noqa: E402
from vicjax.types import (  # noqa: E402
    LinearGaussianDynamics,
    LinearGaussianPolicy,
    QuadraticCost,
    Samples,
    TrajectoryDistribution,
)
from vicjax import ilqg  # noqa: E402  (the C-step; +~35 ms on a ~2 s import)

__version__ = "0.1.0"

__all__ = [
    "LinearGaussianDynamics",
    "LinearGaussianPolicy",
    "QuadraticCost",
    "Samples",
    "TrajectoryDistribution",
    "enable_compilation_cache",
    "ilqg",
]
