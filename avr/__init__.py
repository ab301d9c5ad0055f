"""avr: JAX-vectorised active perception as POMDPs."""
__version__ = "0.1.0"
