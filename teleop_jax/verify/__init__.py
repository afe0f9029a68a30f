"""Evidence about a channel: Lipschitz estimates and bounds, sample-wise and integral passivity.

Pure JAX functions of arrays and callables; what is a lower bound, an upper bound or a plain ratio
is said in each name and docstring.
"""

from .lipschitz import (jacobian_spectral_norm, jacobian_spectral_norms, modulus_of_continuity_lower_bound,
                        product_of_norms_upper_bound, sampled_lipschitz_lower_bound)
from .passivity import integral_passivity, non_expansive_share

__all__ = ["jacobian_spectral_norm", "jacobian_spectral_norms", "modulus_of_continuity_lower_bound",
           "product_of_norms_upper_bound", "sampled_lipschitz_lower_bound", "integral_passivity",
           "non_expansive_share"]
