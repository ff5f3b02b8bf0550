"""Motion capture: clip import/export (BVH, ASF/AMC), markers, metrics, retargeting, priors.

Import the submodules directly (``from physcap_jax.mocap.load import load_clip``); this
file stays free of heavy imports so that ``physcap --help`` is fast.
"""

__all__: list[str] = []
