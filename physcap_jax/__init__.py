"""physcap_jax: physically plausible human motion capture from video (Vondrak 2013) in JAX."""

__version__ = "0.1.0"
