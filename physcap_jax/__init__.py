"""physcap_jax: physically plausible human motion capture from video (Vondrak 2013) in JAX.

A simulated humanoid (rigid parts, joints with limits, motors, frictional contact) is made
to reproduce the motion in a video; poses come out of physics, so they cannot float, skate,
penetrate the ground or jitter. Thesis: M. Vondrak, "Physically Plausible Human Pose and
Control Estimation from Video", Brown University, 2013.

Packages, top layer first (imports only point down the list; see the README):

- ``cli``: the ``physcap`` command (``physcap --help``).
- ``app``: end-to-end jobs on files: simulate a scene, replay and push-test a controller,
  track a capture, previews, plots, export.
- ``bench``: benchmark functions (simulator, rasterizer, controllers, tracking, MuJoCo/MJX).
- ``inference``: particle filters (thesis ch. 4): physics-based, PF and annealed PF.
- ``control``: state-space controllers (thesis 5.4) as rollout policies.
- ``sim``: the simulator (thesis ch. 3): ``sim.setup.standing_world``, ``sim.step.step``,
  ``step_batch``, ``rollout``, ``rollout_batch`` (jit-compiled once per configuration,
  vmappable, differentiable).
- ``vision``: cameras, the soft silhouette rasterizer, likelihoods (eqs. 4.14-4.15),
  background subtraction, calibration.
- ``mocap``: BVH and ASF/AMC clips, retargeting, metrics, PCA, exemplars.
- ``io``: motion.npz, capture directories, camera and scene files, atomic writes.
- ``body``: the body models and their kinematics; ``math``: rotations.

Quick start: README.md, "Using the library"; file formats: docs/formats.md.
"""

__version__ = "0.1.0"
