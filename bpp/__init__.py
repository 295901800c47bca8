"""bpp: the Bingham Policy Parameterization for rotation actions.

The library is torch: distributions over rotations and poses, their exact
normaliser, networks, and the SAC/PPO algorithms, with three hot paths also as
optional C++ CPU kernels built by torch's extension tool (:mod:`bpp.kernels`;
pure torch where they cannot be built). It imports neither the environments
(``envs``) nor the running service (``services``).
"""

from bpp.distributions.bingham import Bingham
from bpp.normalizers.exact import log_normalizer, second_moments

__all__ = ["Bingham", "log_normalizer", "second_moments"]
__version__ = "0.1.0"
