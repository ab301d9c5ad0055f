"""The core: POMDP/MOMDP models, belief filter, bounds, point-based solver, policy, simulation."""
from avr.pomdp.model import (AlphaVectors, ModelError, MOMDP, POMDP, as_momdp, drop_padding,
                             make_momdp, make_pomdp, num_variants, pad_alphas, select, stack,
                             to_flat, unstack)

__all__ = ["AlphaVectors", "ModelError", "MOMDP", "POMDP", "as_momdp", "drop_padding",
           "make_momdp", "make_pomdp", "num_variants", "pad_alphas", "select", "stack", "to_flat",
           "unstack"]
