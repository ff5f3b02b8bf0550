"""Settings of a tracking run (`physcap track`, `inference.tracker.build_tracker`).

No JAX here: the command line reads its defaults from :class:`TrackSettings` (one home for
each default) before anything heavy is imported.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["KNN_MODES", "METHODS", "NOISE_MODELS", "PRIORS", "TrackSettings"]

PRIORS = ("smooth", "constvel", "mocap")
METHODS = ("physics", "pf", "apf")
NOISE_MODELS = ("plausible", "hybrid")
KNN_MODES = ("next", "delta", "accel")  # mocap.exemplars.PREDICT_MODES


@dataclass(frozen=True)
class TrackSettings:
    """Settings of a tracking run (defaults: the thesis' where it gives them).

    Attributes:
        method: "physics" (the physics-based PF), "pf" or "apf" (kinematic baselines).
        prior: temporal prior of the baselines: "smooth", "constvel" or "mocap".
        noise: physics noise model: "hybrid" (thesis default in its experiments) or
            "plausible".
        particles: P >= 2.
        rho: hybrid split of Sigma between desired pose and simulated state.
        noise_scale: Sigma's standard deviations are noise_scale x the training data's
            per-frame change of q (`inference.priors`).
        velocity_noise: factor of the velocity noise of the hybrid model.
        init_spread: initial particle spread in units of Sigma.
        p_active, p_active_impact, impact_speed: policy switching (4.2.2.1).
        k: neighbours of the kernel regression (eq. 4.4).
        knn_w: pose weight w of the exemplar distance (eq. 4.5; thesis 0.9).
        knn_mode: target of the exemplar regression (`mocap.exemplars.predict`): "next"
            (eq. 4.4), "delta" or "accel" (extensions). Measured on CMU 02_01 with priors
            from other subjects' walks (docs/tracking.md): eq. 4.4 snaps the desired
            poses to the other subjects' poses and more than doubles the error.
        layers, shrink, survival: APF layers (5), noise shrink per layer, survival rate.
        likelihood_scale: sharpness of the likelihood (energies times this; 3 measured
            better than 1 and 10 on the walk, docs/tracking.md).
        weight_next: exponent of the second factor of eq. (4.15).
        resampling: "systematic" or "stratified".
        root_magic: the thesis' magic root torques (off by default).
        stance_balance: gain of the torso control through the stance hips
            (`control.tracking.stance_targets`, an extension; 0: off).
        chunk: particles per rasterizer chunk.
        seed: random seed.
    """

    method: str = "physics"
    prior: str = "smooth"
    noise: str = "hybrid"
    particles: int = 1000
    rho: float = 0.5
    noise_scale: float = 1.0
    velocity_noise: float = 0.5
    init_spread: float = 1.0
    p_active: float = 0.9
    p_active_impact: float = 0.0
    impact_speed: float = 1.0
    k: int = 8
    knn_w: float = 0.9
    knn_mode: str = "delta"
    layers: int = 5
    shrink: float = 0.5
    survival: float = 0.5
    likelihood_scale: float = 3.0
    weight_next: float = 1.0
    resampling: str = "systematic"
    root_magic: bool = False
    stance_balance: float = 0.0
    chunk: int = 64
    seed: int = 0

    def check(self) -> None:
        """Raises ValueError naming the first setting out of range."""
        if self.method not in METHODS:
            raise ValueError(f"--method: expected one of {', '.join(METHODS)}, got "
                             f"{self.method!r}")
        if self.prior not in PRIORS:
            raise ValueError(f"--prior: expected one of {', '.join(PRIORS)}, got "
                             f"{self.prior!r}")
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"--noise: expected plausible or hybrid, got {self.noise!r}")
        if self.particles < 2:
            raise ValueError(f"--particles: need at least 2 particles, got {self.particles}")
        if not 0.0 <= self.rho <= 1.0:
            raise ValueError(f"rho must lie in [0, 1], got {self.rho}")
        for name in ("p_active", "p_active_impact"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {v}")
        if self.knn_mode not in KNN_MODES:
            raise ValueError(f"--knn-mode: expected one of {', '.join(KNN_MODES)}, got "
                             f"{self.knn_mode!r}")
        if not self.stance_balance >= 0.0:
            raise ValueError(f"--stance-balance: must be >= 0, got {self.stance_balance}")
        if self.layers < 1:
            raise ValueError(f"APF layers must be >= 1, got {self.layers}")
        if self.resampling not in ("systematic", "stratified"):
            raise ValueError(f"resampling: systematic or stratified, got {self.resampling!r}")

    @property
    def uses_database(self) -> bool:
        return self.method == "physics" or self.prior == "mocap"

    @property
    def reports_map(self) -> bool:
        return self.method == "physics" and self.noise == "plausible"
