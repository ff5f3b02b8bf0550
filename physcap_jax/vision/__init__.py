"""Vision: cameras, soft silhouette rendering, likelihoods, background subtraction.

Submodules are imported explicitly (``from physcap_jax.vision.camera import project``);
this package file stays empty so that importing it costs nothing (no JAX).
"""
