"""The core: POMDP/MOMDP models, belief filter, bounds, point-based solver, policy, simulation."""
from avr.pomdp.model import (AlphaVectors, ModelError, MOMDP, POMDP, as_momdp, make_momdp,
                             make_pomdp, to_flat)

__all__ = ["AlphaVectors", "ModelError", "MOMDP", "POMDP", "as_momdp", "make_momdp", "make_pomdp",
           "to_flat"]
