"""``physcap track``: a capture directory -> motion.npz, track.json, overlay video, plot.

Everything the command writes into ``--out DIR``:

- ``motion.npz``: the keys of docs/formats.md for the method's estimate (``joints``,
  ``q``, ``body_pos``, ``body_quat``, ``contact``, ``com``; the MAP history for the
  physics tracker with physically plausible noise, else the expected pose) plus
  ``joints_expected``, ``joints_map``, ``q_expected``, ``q_map``, ``ess`` (T,),
  ``loglik`` (T,, weighted mean per frame), ``loglik_map`` (T,), ``policy_active`` (T,,
  weighted fraction of active-policy particles), ``valid_fraction`` (T,), ``frame_index``
  (T,, the capture frames tracked), ``height`` / ``body_scale`` (the subject's body,
  fitted to init.json) and ``magic_root`` (the thesis' root torques used or not);
- ``track.json``: settings, the fitted subject, timings (compile apart, per frame: motion
  model and likelihood), per-frame ESS and log-likelihood, ``silhouette_iou`` (the
  estimate's silhouettes against the observed ones: mean, per view, per frame; how well
  it explains each view of a capture without truth), MPJPE when truth.npz exists;
- ``overlay.mp4``: per view, the observed silhouette (grey) with the estimate's
  silhouette outline (red) and its projected markers (green);
- ``track.png``: ESS, log-likelihood, active-policy fraction and foot contacts over time.

All input is checked before anything is written (bad input: one ValueError line, the
command exits 2 with nothing written); motion.npz is written last and atomically, so an
interrupted run leaves no half-written motion file.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["mask_overlay", "parse_frames", "parse_views", "prepare_masks", "silhouette_iou",
           "track_capture",
           "truth_for"]


def parse_views(text: str | None, n_views: int) -> list[int]:
    """``all`` / None -> every view; ``0,2`` -> those views (each in 0..V-1, no repeats)."""
    if text is None or text == "all":
        return list(range(n_views))
    try:
        views = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--views: expected 'all' or view indices like 0,2, got {text!r}"
                         ) from None
    if not views or len(set(views)) != len(views) or min(views) < 0 or max(views) >= n_views:
        raise ValueError(f"--views: indices must be distinct and within 0..{n_views - 1} (the "
                         f"capture has {n_views} views), got {text!r}")
    return views


def parse_frames(text: str | None, n_frames: int) -> tuple[int, int]:
    """``A:B`` (either side may be empty) -> (A, B) with 0 <= A < B <= T."""
    if text is None:
        return 0, n_frames
    a, sep, b = text.partition(":")
    try:
        lo = int(a) if a.strip() else 0
        hi = int(b) if b.strip() else n_frames
    except ValueError:
        raise ValueError(f"--frames: expected A:B, got {text!r}") from None
    if not sep or not (0 <= lo < hi <= n_frames):
        raise ValueError(f"--frames: need 0 <= A < B <= {n_frames} (the capture has "
                         f"{n_frames} frames), got {text!r}")
    return lo, hi


def prepare_masks(masks: np.ndarray, cameras, width: int | None):
    """(V, T, H, W) uint8 masks -> (T, V, H', W') float32 and the cameras at that size:
    resized by area averaging (soft masks) when the capture is wider than `width`."""
    import cv2

    V, T, H, W = masks.shape
    m = np.moveaxis(masks, 0, 1).astype(np.float32)
    if width is None or W <= width:
        return m, list(cameras)
    h = max(1, int(round(H * width / W)))
    out = np.empty((T, V, h, width), np.float32)
    for t in range(T):
        for v in range(V):
            out[t, v] = cv2.resize(m[t, v], (width, h), interpolation=cv2.INTER_AREA)
    return out, [c.resized(width, h) for c in cameras]


def truth_for(cap, lo: int, hi: int):
    """Truth markers (hi - lo, 15, 3) matched by time to frames lo..hi-1, or None."""
    if cap.truth_joints is None:
        return None
    t = np.arange(lo, hi) / cap.fps
    idx = np.rint(t * cap.truth_fps).astype(int)
    if idx.max() >= len(cap.truth_joints):
        return None
    return cap.truth_joints[idx]


def silhouette_iou(body, q, masks, cameras, chunk: int = 32, rast=None) -> np.ndarray:
    """(T, V) intersection over union of the silhouettes of poses q (T, ndof) (the hard
    rasterizer masks) with the observed masks (V, T, H, W): how well an estimate explains
    each view, the agreement between views of a capture without truth. `rast`: the body's
    `Rasterizer` (its compiled programs are reused; None: a new one)."""
    import jax.numpy as jnp

    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    rast = Rasterizer(body) if rast is None else rast
    cams = stack_cameras(list(cameras))
    seen = np.moveaxis(np.asarray(masks) > 0.5, 0, 1)  # (T, V, H, W)
    out = []
    for t0 in range(0, len(q), chunk):
        hyp = np.asarray(rast.masks_from_q(jnp.asarray(q[t0:t0 + chunk], jnp.float32), cams,
                                           hard=True)) > 0.5
        obs = seen[t0:t0 + chunk]
        out.append((hyp & obs).sum((2, 3)) / np.maximum((hyp | obs).sum((2, 3)), 1))
    return np.concatenate(out, 0)


def mask_overlay(path: Path, body, q, masks, cameras, fps: float, joints, rast=None) -> None:
    """overlay.mp4: observed silhouettes with the estimate's outline and markers (`rast`
    as in `silhouette_iou`)."""
    import cv2
    import jax.numpy as jnp

    from physcap_jax.vision.camera import stack_cameras
    from physcap_jax.vision.raster import Rasterizer

    rast = Rasterizer(body) if rast is None else rast
    cams = stack_cameras(list(cameras))
    V, T, H, W = masks.shape
    scale = max(1, int(math.ceil(240 / H)))
    size = (W * scale * V, H * scale)
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(min(fps, 60.0)),
                         size)
    if not wr.isOpened():
        raise RuntimeError(f"{path}: cannot open an mp4 writer")
    try:
        for t0 in range(0, T, 32):
            qs = jnp.asarray(q[t0:t0 + 32], jnp.float32)
            hyp = np.asarray(rast.masks_from_q(qs, cams, hard=True)) > 0.5  # (n, V, H, W)
            for i in range(hyp.shape[0]):
                t = t0 + i
                tiles = []
                for v in range(V):
                    img = np.repeat((masks[v, t] * 160)[..., None], 3, 2).astype(np.uint8)
                    img = cv2.resize(img, (W * scale, H * scale),
                                     interpolation=cv2.INTER_NEAREST)
                    hm = cv2.resize(hyp[i, v].astype(np.uint8), (W * scale, H * scale),
                                    interpolation=cv2.INTER_NEAREST)
                    cnt, _ = cv2.findContours(hm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                    cv2.drawContours(img, cnt, -1, (0, 0, 255), 1)
                    c = cameras[v]
                    pc = joints[t] @ c.R.T + c.t
                    ok = pc[:, 2] > 1e-3
                    uv = (pc[:, :2] / np.where(ok, pc[:, 2], 1.0)[:, None]) @ c.K[:2, :2].T \
                        + c.K[:2, 2]
                    for (u, vv), k in zip(uv, ok):
                        if k:
                            cv2.circle(img, (int((u + 0.5) * scale), int((vv + 0.5) * scale)),
                                       max(1, scale // 2), (0, 255, 0), -1)
                    cv2.putText(img, f"view {v} frame {t}", (4, 12), cv2.FONT_HERSHEY_SIMPLEX,
                                0.35, (255, 255, 255), 1)
                    tiles.append(img)
                wr.write(np.ascontiguousarray(np.concatenate(tiles, 1)))
    finally:
        wr.release()


def _plot(path: Path, est: dict, feet: list[int], P: int) -> None:
    """track.png: four strips (ESS / P, log-likelihood, active fraction, foot contacts)."""
    import cv2

    T = len(est["ess"])
    w, h, pad = 640, 90, 18
    img = np.full((4 * (h + pad) + pad, w + 2 * pad, 3), 255, np.uint8)
    series = [("ESS / particles", est["ess"] / P, (0.0, 1.0)),
              ("log-likelihood", est["loglik"], None),
              ("active policy fraction", est["policy_active"], (0.0, 1.0))]
    xs = pad + (np.arange(T) * (w / max(T - 1, 1))).astype(int)
    for k, (name, y, rng) in enumerate(series):
        top = pad + k * (h + pad)
        y = np.nan_to_num(np.asarray(y, float))
        lo, hi = rng if rng else (float(y.min()), float(y.max()) + 1e-9)
        ys = top + h - ((y - lo) / max(hi - lo, 1e-9) * h).clip(0, h).astype(int)
        cv2.rectangle(img, (pad, top), (pad + w, top + h), (200, 200, 200), 1)
        cv2.polylines(img, [np.stack([xs, ys], 1).astype(np.int32)], False, (180, 60, 0), 1)
        cv2.putText(img, f"{name} [{lo:.3g}, {hi:.3g}]", (pad + 4, top + 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    top = pad + 3 * (h + pad)
    cv2.rectangle(img, (pad, top), (pad + w, top + h), (200, 200, 200), 1)
    cv2.putText(img, "contacts (feet and toes)", (pad + 4, top + 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    con = np.asarray(est["contact"], bool)
    for j, b in enumerate(feet):
        y0 = top + 18 + j * max(1, (h - 20) // max(len(feet), 1))
        for t in np.flatnonzero(con[:, b]):
            cv2.line(img, (int(xs[t]), y0), (int(xs[t]), y0 + 8), (0, 120, 0), 2)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"{path}: cannot encode the plot")
    from physcap_jax.io.atomic import atomic_write_bytes

    atomic_write_bytes(path, buf.tobytes())


def track_capture(capture, out, *, views: str | None = None, frames: str | None = None,
                  prior_data=(), image_width: int | None = 160, video: bool = True,
                  plot: bool = True, progress: bool = True, devices=None, **settings) -> dict:
    """Tracks a capture directory (module docstring).

    Args:
        capture: the capture directory (docs/formats.md).
        out: output directory (created if needed).
        views: "all" or "0,2"; frames: "A:B".
        prior_data: training clips (motion.npz of the same body model, or .bvh/.amc).
        image_width: track at this image width (masks area-resized; None: as captured).
        video, plot: write overlay.mp4 / track.png.
        progress: a tqdm bar per frame on stderr.
        devices: None (one device, the default) or "auto": split the particles over the
            local devices (shard_map) when they divide evenly (`physcap track --split`).
        **settings: `inference.settings.TrackSettings` fields (method, prior, noise,
            particles, seed, rho, likelihood_scale, ...; their defaults where left out).

    Returns:
        The summary (also in track.json).
    """
    from physcap_jax.inference.settings import TrackSettings

    s = TrackSettings(**settings)
    s.check()
    if s.uses_database and not prior_data:
        raise ValueError(f"--prior-data: the {s.method} method"
                         + (" with the mocap prior" if s.method != "physics" else "")
                         + " needs training clips (motion.npz of vondrak18, or .bvh/.amc)")
    # ---- everything read and checked before anything is written
    from physcap_jax.io.capture import load_capture

    try:
        cap = load_capture(capture)
    except FileNotFoundError as e:
        if str(e).endswith("init.json holds the rough first-frame pose of the capture)"):
            raise FileNotFoundError(
                f"{Path(capture) / 'init.json'}: file not found; tracking needs the rough "
                "first-frame pose: write {\"joints\": [[x, y, z] x 15]} (docs/formats.md "
                "marker order), e.g. with physcap silhouettes --init-joints, or physcap "
                "render, which writes it from the motion's first frame") from None
        raise
    vsel = parse_views(views, cap.n_views)
    lo, hi = parse_frames(frames, cap.n_frames)
    truth = truth_for(cap, lo, hi)
    if lo == 0:
        init = cap.init_joints
    elif truth is not None:
        init = truth[0]
    else:
        raise ValueError(f"--frames {frames}: init.json is the pose of frame 0; starting "
                         "later needs truth.npz (its markers at frame A) or --frames 0:B")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    from physcap_jax.inference.priors import prior_data as load_prior
    from physcap_jax.inference.tracker import subject_from_init

    body, q0, fit, body_scale = subject_from_init(init, cap.fps, "vondrak18")
    pdata = load_prior(list(prior_data), "vondrak18", cap.fps) if prior_data else None
    masks_all = cap.masks[vsel][:, lo:hi]
    obs, cams = prepare_masks(masks_all, [cap.cameras[v] for v in vsel], image_width)

    # ---- track
    from physcap_jax.app.progress import compile_then_bar
    from physcap_jax.inference.tracker import build_tracker, estimates, mpjpe

    t_start = time.perf_counter()
    tr = build_tracker(s, obs, cams, cap.fps, q0, body, pdata, devices=devices)
    n = hi - lo
    with compile_then_bar("the tracker", n, f"track {s.method}", enabled=progress) as update:
        res = tr.run(progress=lambda _t: update(1))
    wall = time.perf_counter() - t_start
    est = estimates(tr, res)
    mo = np.asarray(tr.timings.get("motion_s", [0.0]))
    li = np.asarray(tr.timings.get("likelihood_s", [0.0]))
    steady = slice(1, None) if len(mo) > 1 else slice(None)
    per_frame = float(np.mean(mo[steady] + li[steady])) if len(mo) else 0.0
    summary = {
        "capture": str(capture), "out": str(out), "method": s.method,
        "prior": s.prior if s.method != "physics" else "exemplars (active) / passive",
        "noise": s.noise if s.method == "physics" else "additive",
        "estimate": est["estimate"], "particles": s.particles, "devices": tr.devices,
        "views": vsel,
        "frames": [lo, hi], "fps": cap.fps, "sim_steps_per_frame": tr.steps,
        "image_size": [int(obs.shape[3]), int(obs.shape[2])], "seed": s.seed,
        "settings": {k: getattr(s, k) for k in s.__dataclass_fields__},
        "prior_data": list(map(str, prior_data)), "subject_height_m": float(body.height),
        "init_fit_mm": 1000.0 * fit, "magic_root": bool(s.root_magic),
        "timing": {"wall_s": wall, "compile_s": float(mo[0] + li[0]) if len(mo) else 0.0,
                   "per_frame_s": per_frame,
                   "frames_per_s": 1.0 / per_frame if per_frame > 0 else None,
                   "motion_s": float(np.mean(mo[steady])),
                   "likelihood_s": float(np.mean(li[steady]))},
        "ess": est["ess"].tolist(), "loglik": est["loglik"].tolist(),
        "mean_ess": float(est["ess"].mean()),
        "mean_policy_active": float(est["policy_active"].mean()),
    }
    from physcap_jax.vision.raster import Rasterizer

    rast = Rasterizer(body)  # one for the IoU and the overlay: their programs compile once
    iou = silhouette_iou(body, est["q"], np.moveaxis(obs, 0, 1), cams, rast=rast)
    summary["silhouette_iou"] = {"mean": float(iou.mean()),
                                 "per_view": iou.mean(0).round(4).tolist(),
                                 "per_frame": iou.mean(1).round(4).tolist()}
    if truth is not None:
        a, r = mpjpe(est["joints"], truth)
        ae, re_ = mpjpe(est["joints_expected"], truth)
        am, rm = mpjpe(est["joints_map"], truth)
        summary.update({"mpjpe_mm": a, "mpjpe_rel_mm": r, "mpjpe_expected_mm": ae,
                        "mpjpe_expected_rel_mm": re_, "mpjpe_map_mm": am,
                        "mpjpe_map_rel_mm": rm})

    # ---- outputs: video and plot first, motion.npz last (atomic)
    from physcap_jax.io.atomic import atomic_path, atomic_write_text
    from physcap_jax.io.motion import save_motion

    out.mkdir(parents=True, exist_ok=True)
    if video:
        with atomic_path(out / "overlay.mp4") as tmp:
            mask_overlay(tmp, body, est["q"], np.moveaxis(obs, 0, 1), cams, cap.fps,
                     est["joints"], rast=rast)
    if plot:
        names = [p.name for p in body.parts]
        feet = [names.index(b) for b in ("l_foot", "l_toes", "r_foot", "r_toes")
                if b in names]
        _plot(out / "track.png", est, feet, s.particles)
    atomic_write_text(out / "track.json", json.dumps(summary, indent=1) + "\n")
    arrays = {"fps": float(cap.fps), "body_model": body.name, "joints": est["joints"],
              "q": est["q"], "body_pos": est["body_pos"], "body_quat": est["body_quat"],
              "contact": np.asarray(est["contact"], bool), "com": est["com"],
              "joints_expected": est["joints_expected"], "joints_map": est["joints_map"],
              "q_expected": est["q_expected"], "q_map": est["q_map"], "ess": est["ess"],
              "loglik": np.nan_to_num(est["loglik"], neginf=-1e30),
              "loglik_map": np.nan_to_num(est["loglik_map"], neginf=-1e30),
              "policy_active": est["policy_active"], "valid_fraction": est["valid_fraction"],
              "frame_index": np.arange(lo, hi), "height": float(body.height),
              "body_scale": body_scale, "magic_root": bool(s.root_magic)}
    with atomic_path(out / "motion.npz") as tmp:
        save_motion(tmp, **arrays)
    return summary
