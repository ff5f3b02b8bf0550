"""The tracker set-up and runs (inference.tracker, inference.physics, inference.likelihood):
the coupled likelihood against a direct computation, deterministic runs for a seed,
the physics motion model's policy switching and physical validity (slow)."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.kinematics import Kinematics
from physcap_jax.body.models import get_body_model
from physcap_jax.inference.likelihood import Observations, dynamic_pose_log_likelihood
from physcap_jax.inference.priors import PriorData
from physcap_jax.inference.tracker import TrackSettings, build_tracker
from physcap_jax.io.camera import Camera
from physcap_jax.vision.camera import stack_cameras
from physcap_jax.vision.likelihood import frame_energy
from physcap_jax.vision.raster import Rasterizer

W, H = 40, 24


@pytest.fixture(scope="module")
def scene():
    body = get_body_model("vondrak18")
    kin = Kinematics(body)
    q = np.asarray(kin.stand_pose(), float)
    q[2] += 0.01
    T = 4
    qs = np.stack([q + np.r_[0.02 * t, 0, 0, np.zeros(len(q) - 3)] for t in range(T)])
    cams = [Camera.look_at([0, -6, 1.0], [0, 0, 0.9], W, H, fov_x_deg=40.0)]
    rast = Rasterizer(body)
    masks = (np.asarray(rast.masks_from_q(jnp.asarray(qs, jnp.float32),
                                          stack_cameras(cams), hard=True)) > 0.5
             ).astype(np.float32)
    # prior data: a small sway around the pose
    t = np.arange(60) / 30.0
    clip = np.tile(q, (60, 1))
    clip[:, 6:] += 0.05 * np.sin(2 * np.pi * t)[:, None]
    from physcap_jax.mocap.retarget import pose_velocity

    qd = pose_velocity(clip, 30.0)
    prior = PriorData(((clip, qd),), 30.0, np.full(len(q), 0.01), qd.std(0) + 0.01, ("s",))
    return body, qs, masks, cams, rast, prior


def test_coupled_likelihood_matches_direct_computation(scene):
    body, qs, masks, cams, rast, _ = scene
    obs = Observations(jnp.asarray(masks), stack_cameras(cams))
    rng = np.random.default_rng(0)
    q = jnp.asarray(qs[1] + 0.05 * rng.standard_normal((5, qs.shape[1])), jnp.float32)
    qn = q + 0.02
    programs = dynamic_pose_log_likelihood.cache_size()
    # chunks of 2 (the last one padded)
    ll = np.asarray(dynamic_pose_log_likelihood(rast, obs, q, qn, 1, scale=3.0, chunk=2))
    # the direct computation: forward kinematics and masks of all 10 poses in one call
    both = rast.masks_from_q(jnp.concatenate([q, qn]), obs.cams)
    e1 = frame_energy(both[:5], obs.masks[1][None])
    e2 = frame_energy(both[5:], obs.masks[2][None])
    np.testing.assert_allclose(ll, -3.0 * np.asarray(e1 + e2), rtol=1e-5, atol=1e-5)
    # last frame: no I_{t+1}, the second factor is left out (one chunk: the plain path)
    ll3 = np.asarray(dynamic_pose_log_likelihood(rast, obs, q, qn, 3, scale=1.0))
    e3 = frame_energy(both[:5], obs.masks[3][None])
    np.testing.assert_allclose(ll3, -np.asarray(e3), rtol=1e-5, atol=1e-5)
    # the truth pose scores best (the same program as the first call: new values only)
    truth = jnp.asarray(qs[1] + np.array([0.0, 0.3, -0.3, 0.15, -0.15])[:, None], jnp.float32)
    llt = np.asarray(dynamic_pose_log_likelihood(rast, obs, truth, truth, 1, chunk=2))
    assert llt[0] > llt[1:].max(), llt
    assert dynamic_pose_log_likelihood.cache_size() == programs + 2


def test_pf_run_is_deterministic(scene):
    body, qs, masks, cams, _, prior = scene
    s = TrackSettings(method="pf", prior="constvel", particles=6, chunk=4)
    tr = build_tracker(s, masks, cams, 30.0, qs[0], body, prior, devices=None)
    a, b = tr.run(), tr.run()
    np.testing.assert_array_equal(a.records["q"], b.records["q"])
    np.testing.assert_array_equal(a.ancestors, b.ancestors)
    s2 = TrackSettings(method="pf", prior="constvel", particles=6, chunk=4, seed=1)
    c = build_tracker(s2, masks, cams, 30.0, qs[0], body, prior, devices=None).run()
    assert not np.array_equal(a.records["q"], c.records["q"])


@pytest.mark.slow
def test_physics_motion_model(scene):
    """Simulated particles stay valid (no penetration, within limits); the policy flag
    follows p_active (1: all active; 0: all passive); a passive body falls, an active one
    holds its pose better."""
    body, qs, masks, cams, _, prior = scene
    out = {}
    for pa in (1.0, 0.0):
        # eq. 4.4 (the exemplars' next poses: the prior sways around one pose); the
        # default delta regression moves the pose by the exemplars' changes instead
        s = TrackSettings(method="physics", particles=4, p_active=pa, p_active_impact=pa,
                          noise="plausible", chunk=4, knn_mode="next")
        tr = build_tracker(s, masks, cams, 30.0, qs[0], body, prior, devices=None)
        res = tr.run()
        rec = res.records
        assert np.all(rec["valid"][1:]), rec["valid"]
        assert np.all(rec["active"][1:] == bool(pa))
        out[pa] = np.asarray(rec["q"])
    # joint-angle drift from the initial pose after 3 frames: motors hold, passive sags
    drift = {pa: np.abs(out[pa][-1, :, 6:] - qs[0][6:]).mean() for pa in out}
    assert drift[1.0] < drift[0.0]


def test_tracker_compiles_once_per_configuration(scene):
    """A second tracker of the same configuration with other observations, noise and
    training data reuses the compiled programs (one trace each), and its run equals that
    of a tracker compiled afresh (the new data is used, not the first tracker's)."""
    from physcap_jax.inference import tracker as trk

    body, qs, masks, cams, _, prior = scene
    s = TrackSettings(method="pf", prior="mocap", particles=6, chunk=4)
    trk._COMPILED.clear()
    a = build_tracker(s, masks, cams, 30.0, qs[0], body, prior, devices=None)
    a.run()
    masks2 = masks[:, :, ::-1].copy()  # other silhouettes of the same shapes
    clip, qd = prior.clips[0]
    prior2 = PriorData(((clip[::-1].copy(), -qd[::-1]),), prior.fps, 2.0 * prior.sigma,
                       prior.qdot_std, ("r",))
    b = build_tracker(s, masks2, cams, 30.0, qs[0], body, prior2, devices=None)
    assert b.compiled[0] is a.compiled[0] and b.compiled[1] is a.compiled[1]
    rb = b.run()
    assert a.compiled[0]._cache_size() == 1 and a.compiled[1]._cache_size() == 1
    trk._COMPILED.clear()
    c = build_tracker(s, masks2, cams, 30.0, qs[0], body, prior2, devices=None)
    assert c.compiled[0] is not a.compiled[0]
    rc = c.run()
    np.testing.assert_allclose(rb.records["q"], rc.records["q"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rb.loglik, rc.loglik, rtol=1e-4, atol=1e-4)


_SPLIT_RUN = """
import os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + \\
    " --xla_force_host_platform_device_count=2"
import numpy as np
import jax
import jax.numpy as jnp
sys.path.insert(0, sys.argv[1])
import test_inference_tracker as t
from physcap_jax.inference.tracker import TrackSettings, build_tracker
assert len(jax.local_devices()) == 2
body, qs, masks, cams, _, prior = t.scene.__wrapped__()
s = TrackSettings(method="physics", particles=512, noise="plausible")
tr = build_tracker(s, masks, cams, 30.0, qs[0], body, prior, devices="auto")
res = tr.run()
assert tr.devices == 2
valid = np.asarray(res.records["valid"][1:])
assert valid.mean() > 0.5, valid.mean()
assert np.all(np.isfinite(np.asarray(res.records["q"])))
print("split ok")
"""


def test_the_physics_filter_split_over_two_devices_runs(tmp_path):
    """The physics filter with 512 particles split over two CPU devices (`physcap track
    --split`) runs to the end, most particles valid. Pass 1 of its control once solved
    with LAPACK's batched LU, whose thread-pool tasks deadlocked when both devices ran it
    at this batch (it hung; 8 particles did not), so the run has a time limit."""
    import os
    import subprocess
    import sys

    script = tmp_path / "split_run.py"
    script.write_text(_SPLIT_RUN)
    out = subprocess.run([sys.executable, str(script), os.path.dirname(__file__)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "split ok" in out.stdout
