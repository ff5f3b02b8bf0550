"""Background subtraction (thesis 5.5, MOG2, KNN) on a synthetic video with a known mask;
the `silhouettes` command: capture directory, camera scaling, bad input -> exit 2."""

import argparse
import json

import cv2
import numpy as np
import pytest

from physcap_jax.app.synth import moving_ellipse_video
from physcap_jax.io.camera import Camera
from physcap_jax.io.capture import load_capture
from physcap_jax.vision import silhouettes as S

W, H, T = 192, 128, 30


def make_video(path, seed=0, plate_path=None):
    """synth.moving_ellipse_video: a moving, rotating ellipse over a noisy texture (mp4v)."""
    return moving_ellipse_video(path, T, W, H, seed=seed, plate_path=plate_path)


def iou(a, b):
    a, b = np.asarray(a) > 0, np.asarray(b) > 0
    return (a & b).sum(axis=(-2, -1)) / np.maximum((a | b).sum(axis=(-2, -1)), 1)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    d = tmp_path_factory.mktemp("vid")
    gt = make_video(d / "v.mp4", seed=0, plate_path=d / "plate.mp4")
    return d, gt


# Measured (seeds 0, 1, 2; docs/vision_data.md): mean IoU thesis 0.94 (median background)
# / 0.96 (plate), mog2 0.93 / 0.92, knn 0.96 / 0.96; the worst frame >= 0.88. The bounds
# leave ~0.03-0.05 for codec differences between machines.
@pytest.mark.parametrize("method,use_plate,mean_min,frame_min", [
    ("thesis", False, 0.90, 0.85), ("thesis", True, 0.92, 0.88),
    ("mog2", False, 0.88, 0.83), ("mog2", True, 0.87, 0.82),
    ("knn", False, 0.92, 0.88), ("knn", True, 0.92, 0.88),
])
def test_methods_recover_the_mask(video, method, use_plate, mean_min, frame_min):
    d, gt = video
    frames, fps, full = S.read_video(d / "v.mp4")
    assert frames.shape == (T, H, W, 3) and fps == pytest.approx(30.0) and full == (W, H)
    plate = S.read_video(d / "plate.mp4")[0][1] if use_plate else None
    m = S.extract_masks(frames, plate, S.SilhouetteOptions(method=method))
    score = iou(m, gt)
    assert score.mean() >= mean_min, score
    assert score.min() >= frame_min, score


def test_thesis_threshold_matters(video):
    """Distance 2 (inside the noise) marks much background: the threshold is really used."""
    d, gt = video
    frames = S.read_video(d / "v.mp4")[0]
    m = S.extract_masks(frames, None, S.SilhouetteOptions(method="thesis", threshold=2.0))
    assert iou(m, gt).mean() < 0.6


def test_mahalanobis_distance_and_robust_covariance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    cov = A @ A.T + np.eye(5)
    img = rng.integers(0, 255, (20, 30, 3)).astype(np.uint8)
    bg = rng.integers(0, 255, (20, 30, 3)).astype(np.uint8)
    model = S.ThesisBackground(S.feature_image(bg), cov)
    dlt = S.feature_image(img) - S.feature_image(bg)
    ref = np.sqrt(np.einsum("hwi,ij,hwj->hw", dlt, np.linalg.inv(cov), dlt))
    np.testing.assert_allclose(model.distance(img), ref, rtol=1e-4, atol=1e-3)
    # gradient features: Sobel / 8 of the grey image (a unit ramp has gradient 1)
    ramp = np.repeat(np.repeat(np.arange(30, dtype=np.uint8)[None, :, None], 20, 0), 3, 2)
    f = S.feature_image(ramp)
    assert f[10, 10, 3] == pytest.approx(1.0) and f[10, 10, 4] == pytest.approx(0.0)
    # robust covariance: 20 % gross outliers do not inflate the Gaussian estimate
    x = rng.multivariate_normal(np.zeros(5), cov, size=40000)
    x[:8000] = rng.uniform(-60, 60, size=(8000, 5))
    est = S.robust_covariance(x)
    np.testing.assert_allclose(np.diag(est), np.diag(cov), rtol=0.08)
    assert np.max(np.abs(est - cov)) < 0.1 * np.max(np.abs(cov))


def test_clean_mask_largest_and_holes():
    m = np.zeros((40, 60), bool)
    m[5:35, 5:25] = True  # big
    m[15:20, 12:16] = False  # a hole
    m[10:14, 40:44] = True  # small blob
    opts = S.SilhouetteOptions(open_px=0, close_px=0, largest=True, fill_holes=True)
    out = S.clean_mask(m, opts)
    assert out[17, 14] and not out[12, 42] and out.sum() == 30 * 20


def _parser():
    p = argparse.ArgumentParser(prog="physcap")
    sub = p.add_subparsers(dest="command", required=True)
    from physcap_jax.cli.vision_data import register

    register(sub, argparse.RawDescriptionHelpFormatter)
    return p


def run_cli(argv):
    """As physcap_jax.cli.main: ValueError / FileNotFoundError -> exit status 2."""
    args = _parser().parse_args(argv)
    try:
        return 0, args.handler(args)
    except (ValueError, FileNotFoundError) as e:
        return 2, str(e)


def _camera(path, w=W, h=H):
    cam = Camera.look_at((4.0, 0.0, 1.5), (0.0, 0.0, 1.0), w, h, name="c0")
    path.write_text(json.dumps(cam.to_dict()))
    return cam


def test_command_writes_capture_with_scaled_camera(video, tmp_path):
    d, gt = video
    cam = _camera(tmp_path / "cam.json")
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"joints": np.zeros((15, 3)).tolist()}))
    out = tmp_path / "cap"
    roi = (16, 8, 160, 112)
    rc, summary = run_cli(["silhouettes", str(d / "v.mp4"), "--out", str(out), "--camera",
                           str(tmp_path / "cam.json"), "--roi", ",".join(map(str, roi)),
                           "--width", "80", "--init", str(init), "--frames", "--no-progress"])
    assert rc == 0, summary
    assert "1 view(s) x 30 frames" in summary and "80x56" in summary
    c = load_capture(out)
    assert c.masks.shape == (1, T, 56, 80) and c.fps == pytest.approx(30.0)
    # K: principal point shifted by the ROI origin, then scaled by 80/160 = 56/112 = 0.5
    K = c.cameras[0].K
    assert K[0, 0] == pytest.approx(cam.K[0, 0] * 0.5)
    assert K[0, 2] == pytest.approx((cam.K[0, 2] - 16 + 0.5) * 0.5 - 0.5)
    assert K[1, 2] == pytest.approx((cam.K[1, 2] - 8 + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(c.cameras[0].R, cam.R)
    ref = S.resample_masks(gt[:, 8:120, 16:176] > 0, (80, 56))
    assert iou(c.masks[0], ref).mean() > 0.85
    assert (out / "preview.mp4").stat().st_size > 1000
    assert (out / "frames" / "view0" / "000029.png").is_file()


def test_without_camera_or_init(video, tmp_path):
    d, _ = video
    out = tmp_path / "cap"
    rc, summary = run_cli(["silhouettes", str(d / "v.mp4"), "--out", str(out),
                           "--no-preview", "--no-progress", "--max-frames", "5"])
    assert rc == 0, summary
    assert "no init.json" in summary and "assumed camera" in summary
    c = load_capture(out, require_init=False)
    assert c.masks.shape == (1, 5, 107, 160)  # width 160, height by the 192:128 aspect
    assert c.cameras[0].name.startswith("assumed")
    assert not (out / "init.json").exists()


def test_bad_input_exit_2_nothing_written(video, tmp_path):
    d, _ = video
    out = tmp_path / "cap"
    bad = tmp_path / "bad.mp4"
    bad.write_text("not a video")
    rc, msg = run_cli(["silhouettes", str(bad), "--out", str(out), "--no-progress"])
    assert rc == 2 and "bad.mp4" in msg and "cannot read video" in msg
    empty = tmp_path / "empty.mp4"
    wr = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
    wr.release()
    rc, msg = run_cli(["silhouettes", str(empty), "--out", str(out), "--no-progress"])
    assert rc == 2 and "empty.mp4" in msg
    # two videos, one camera
    _camera(tmp_path / "cam.json")
    rc, msg = run_cli(["silhouettes", str(d / "v.mp4"), str(d / "v.mp4"), "--out", str(out),
                       "--camera", str(tmp_path / "cam.json"), "--no-progress"])
    assert rc == 2 and "1 camera(s) for 2 video(s)" in msg
    rc, msg = run_cli(["silhouettes", str(d / "v.mp4"), "--out", str(out), "--roi",
                       "100,100,150,150", "--no-progress"])
    assert rc == 2 and "roi" in msg
    rc, msg = run_cli(["silhouettes", str(tmp_path / "missing.mp4"), "--out", str(out)])
    assert rc == 2 and "missing.mp4" in msg
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mp4", "cam.json", "empty.mp4"]


def test_camera_matching_rules():
    cam = Camera.look_at((4.0, 0.0, 1.5), (0.0, 0.0, 1.0), 1088, 1920)
    same = S.match_camera_to_video(cam, (1088, 1920), "c")
    assert same is cam
    crop = S.match_camera_to_video(cam, (1080, 1920), "c")  # codec padding: K unchanged
    assert (crop.width, crop.height) == (1080, 1920)
    np.testing.assert_allclose(crop.K, cam.K)
    half = S.match_camera_to_video(cam, (544, 960), "c")
    assert half.K[0, 0] == pytest.approx(cam.K[0, 0] / 2)
    with pytest.raises(ValueError, match="does not match"):
        S.match_camera_to_video(cam, (1920, 1080), "c")


P2S = "/work/shared/data/video/pose2sim"


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.isdir(P2S), reason="pose2sim videos missing")
def test_pose2sim_views_agree_with_the_calibration(tmp_path):
    """Real data, 4 views (~1-2 min): the silhouette centroids of all views triangulate to
    one point per frame (Qualisys import, codec-padding crop, K scaling and masks all
    right): measured median reprojection 2.8 px at 160x284, centroid height ~0.98 m."""
    out = tmp_path / "cap"
    videos = [f"{P2S}/cam0{i}.mp4" for i in range(1, 5)]
    rc, msg = run_cli(["silhouettes", *videos, "--camera", f"{P2S}/Calib.qca.txt",
                       "--largest", "--out", str(out), "--no-preview", "--no-progress"])
    assert rc == 0, msg
    c = load_capture(out, require_init=False)
    assert c.masks.shape == (4, 100, 284, 160)
    fg = c.masks.mean(axis=(1, 2, 3))
    assert np.all((fg > 0.02) & (fg < 0.2)), fg
    errs, zs = [], []
    for t in range(c.n_frames):
        rows, obs = [], []
        for v, cam in enumerate(c.cameras):
            ys, xs = np.nonzero(c.masks[v, t])
            uv = np.array([xs.mean(), ys.mean()])
            xy = cv2.undistortPoints(uv.reshape(1, 1, 2), cam.K, cam.dist).reshape(2)
            P = np.hstack([cam.R, cam.t[:, None]])
            rows += [xy[0] * P[2] - P[0], xy[1] * P[2] - P[1]]
            obs.append((cam, uv))
        X = np.linalg.svd(np.array(rows))[2][-1]
        X = X[:3] / X[3]
        zs.append(X[2])
        for cam, uv in obs:
            p, _ = cv2.projectPoints(X.reshape(1, 1, 3), cv2.Rodrigues(cam.R)[0], cam.t,
                                     cam.K, cam.dist)
            errs.append(np.linalg.norm(p.reshape(2) - uv))
    assert np.median(errs) < 4.0, np.median(errs)
    assert 0.7 < np.median(zs) < 1.3


def test_through_physcap_main_when_registered(tmp_path, capsys):
    """`physcap silhouettes` via cli.main."""
    from physcap_jax.cli import main as cli

    sub = next(a for a in cli._parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert "silhouettes" in sub.choices
    bad = tmp_path / "bad.mp4"
    bad.write_text("x")
    assert cli.main(["silhouettes", str(bad), "--out", str(tmp_path / "cap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("physcap silhouettes: error:") and "bad.mp4" in err
    assert "\n" not in err and not (tmp_path / "cap").exists()


def test_overlay_label_has_no_stray_glyphs():
    """The label's halo stays within two pixels of its dark ink (a thicker second pen used
    to run ahead of the text and leave stray glyph pieces after it)."""
    from physcap_jax.vision.silhouettes import overlay

    frame = np.full((90, 400, 3), 128, np.uint8)
    out = overlay(frame, np.zeros((9, 40), bool), label="cam01.mp4 frame 12/300")
    changed = np.flatnonzero((out != 128).any(-1).any(0))
    dark = np.flatnonzero((out.max(-1) < 60).any(0))
    assert len(dark) > 40 and changed.max() <= dark.max() + 2 and changed.min() >= dark.min() - 2
