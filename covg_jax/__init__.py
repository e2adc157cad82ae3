"""covg-jax: CoVG-MPC visual servoing of a wheeled robot with a pan-tilt camera, in JAX."""

__version__ = "0.1.0"
