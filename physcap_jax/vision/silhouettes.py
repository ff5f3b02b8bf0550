"""Background subtraction: videos -> silhouette masks -> a capture directory.

Methods (``method``):

- ``"thesis"`` (thesis 5.5, "The background model comprised the mean color image and
  an intensity gradient, along with a single 5D covariance matrix (estimated over the
  entire image)"): every pixel has the 5-D feature f = (B, G, R, dI/dx, dI/dy) (colour
  and the Sobel gradient of the grey image, /8 so that a unit step costs one grey
  level). The background model is the feature image mu of the background image and
  one 5 x 5 covariance S of the residuals f_t - mu pooled over all pixels of the video
  (robust, trimmed estimate: the residual pixels of the person are outliers, see
  :func:`robust_covariance`). A pixel is foreground when its Mahalanobis distance
  sqrt((f - mu)^T S^-1 (f - mu)) exceeds ``threshold`` (default 12: compressed video
  has heavy-tailed residuals, see docs/vision_data.md).
- ``"mog2"`` / ``"knn"``: OpenCV's adaptive mixture-of-Gaussians (Zivkovic 2004) and
  K-nearest-neighbour (Zivkovic & van der Heijden 2006) subtractors. The model is primed
  with the background image (min(history, 200) times), then runs the usual single online
  pass, learning while it labels (moving trees or flicker become background modes; a
  person who stays still long enough does too). Shadows (value 127) are background. ``threshold`` is
  OpenCV's ``varThreshold`` (default 64) / ``dist2Threshold`` (default 1600), four
  times OpenCV's own defaults (16, 400), which mark compression noise as foreground.

The background image is a clean plate (``background=``) or the per-pixel temporal
median of the video (the person must not stay on a pixel for half of the frames).

Processing happens at ``proc_width`` pixels across (after the optional region of
interest crop), then morphology (opening, closing, optional hole filling and
largest-component selection), then area resampling to the working resolution and a
0.5 threshold. The camera follows the same crop and scaling (K shifted by the ROI
origin, then scaled with ``Camera.resized``).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "METHODS",
    "SilhouetteOptions",
    "ThesisBackground",
    "clean_mask",
    "crop_camera",
    "draw_label",
    "extract_masks",
    "feature_image",
    "match_camera_to_video",
    "open_video",
    "read_video",
    "resample_masks",
    "robust_covariance",
    "temporal_median",
]

METHODS = ("thesis", "mog2", "knn")
DEFAULT_THRESHOLD = {"thesis": 12.0, "mog2": 64.0, "knn": 1600.0}
_GRAD_SCALE = 1.0 / 8.0  # Sobel 3x3 of a unit step is 4 per side: /8 -> one grey level
_SAMPLE_PIXELS = 400_000  # residual pixels used for the covariance estimate
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class SilhouetteOptions:
    """Background subtraction settings (module docstring).

    Attributes:
        method: "thesis", "mog2" or "knn".
        threshold: Method threshold (None: DEFAULT_THRESHOLD[method]).
        open_px, close_px: Elliptic kernel sizes of the morphological opening / closing
            at the processing resolution (0: off).
        fill_holes: Fill holes inside each silhouette.
        largest: Keep only the largest connected component (plus components at least
            ``keep_ratio`` times its area).
        keep_ratio: See ``largest``.
        proc_width: Processing width in pixels (the ROI is scaled to it; never up).
        history: MOG2/KNN history length.
    """

    method: str = "thesis"
    threshold: float | None = None
    open_px: int = 3
    close_px: int = 7
    fill_holes: bool = True
    largest: bool = False
    keep_ratio: float = 0.25
    proc_width: int = 640
    history: int = 500

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: unknown {self.method!r} (one of {', '.join(METHODS)})")
        if self.threshold is not None and not (self.threshold > 0
                                               and math.isfinite(self.threshold)):
            raise ValueError(f"threshold: must be a finite number > 0, got {self.threshold}")
        if self.open_px < 0 or self.close_px < 0:
            raise ValueError("open/close: kernel sizes must be >= 0")
        if self.proc_width < 8:
            raise ValueError(f"proc_width: must be >= 8, got {self.proc_width}")

    @property
    def thr(self) -> float:
        return DEFAULT_THRESHOLD[self.method] if self.threshold is None else self.threshold


# ------------------------------------------------------------------------------ video

# FFmpeg's log level inside OpenCV (AV_LOG_FATAL): OpenCV reads OPENCV_FFMPEG_LOGLEVEL once,
# when its FFmpeg backend starts, and by default prints FFmpeg's errors ("moov atom not
# found" for a file that is not a video) on stderr before our own one-line message
_FFMPEG_LOGLEVEL = "8"


@contextlib.contextmanager
def _native_stderr_silenced():
    """Discards what native code writes to file descriptor 2 meanwhile (FFmpeg logs of a
    process whose FFmpeg backend started before `_FFMPEG_LOGLEVEL` could take effect)."""
    import sys

    try:
        sys.stderr.flush()
    except (AttributeError, OSError, ValueError):
        pass
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (a detached process): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def open_video(path: str | os.PathLike):
    """``cv2.VideoCapture`` of a file without FFmpeg's own messages on stderr.

    The caller checks ``isOpened()`` and the first ``read()`` and reports problems in its
    own words. Sets ``OPENCV_FFMPEG_LOGLEVEL`` (unless already set) to FFmpeg's fatal
    level before OpenCV's FFmpeg backend first starts, so decoding messages stay quiet too;
    the open itself runs with native stderr silenced, for a process whose backend had
    started earlier.
    """
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", _FFMPEG_LOGLEVEL)
    with _native_stderr_silenced():
        return cv2.VideoCapture(os.fspath(path))


def read_video(path: str | os.PathLike, roi: Sequence[int] | None = None,
               proc_width: int | None = None, start: int = 0, max_frames: int | None = None,
               progress: bool = False) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Reads frames, crops the ROI and scales them to the processing width.

    Args:
        path: Video file (anything OpenCV reads) or an image file (one frame).
        roi: Optional (x, y, w, h) in full-resolution pixels.
        proc_width: Scale the (cropped) frames to this width (INTER_AREA; never up).
        start: First frame index.
        max_frames: Read at most this many frames.
        progress: tqdm bar on stderr.

    Returns:
        frames (T, h, w, 3) uint8 BGR, fps (0 for images), the full (width, height).

    Raises:
        ValueError: Unreadable file, no frames, or an ROI outside the image.
    """
    from tqdm import tqdm

    src = os.fspath(path)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"{src}: video file not found")
    if Path(src).suffix.lower() in _IMAGE_EXT:
        img = cv2.imread(src, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{src}: cannot read image")
        full = (img.shape[1], img.shape[0])
        x, y, w, h = _check_roi(src, roi, full)
        img = img[y:y + h, x:x + w]
        if proc_width is not None and proc_width < w:
            img = cv2.resize(img, (int(proc_width), max(1, round(h * proc_width / w))),
                             interpolation=cv2.INTER_AREA)
        return img[None], 0.0, full
    cap = open_video(src)
    if not cap.isOpened():
        raise ValueError(f"{src}: cannot read video (not a video file OpenCV can open)")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    frames = []
    full = None
    size = None
    try:
        i = 0
        total = max_frames if max_frames is not None else max(n_total - start, 0) or None
        with tqdm(total=total, desc=f"read {Path(src).name}", unit="frame",
                  disable=not progress, leave=False) as bar:
            while max_frames is None or len(frames) < max_frames:
                ok, img = cap.read()
                if not ok or img is None:
                    break
                if i < start:
                    i += 1
                    continue
                i += 1
                if img.ndim == 2:
                    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
                if full is None:
                    full = (img.shape[1], img.shape[0])
                    x, y, w, h = _check_roi(src, roi, full)
                    if proc_width is not None and proc_width < w:
                        size = (int(proc_width), max(1, round(h * proc_width / w)))
                    else:
                        size = (w, h)
                img = img[y:y + h, x:x + w]
                if size != (w, h):
                    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
                frames.append(img)
                bar.update(1)
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"{src}: cannot read video (no frames"
                         f"{f' from frame {start}' if start else ''})")
    return np.stack(frames), fps, full


def _check_roi(src: str, roi, full: tuple[int, int]) -> tuple[int, int, int, int]:
    W, H = full
    if roi is None:
        return 0, 0, W, H
    x, y, w, h = (int(v) for v in roi)
    if w < 2 or h < 2 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ValueError(f"{src}: roi: ({x}, {y}, {w}, {h}) must lie inside the {W}x{H} "
                         f"image with w, h >= 2")
    return x, y, w, h


def temporal_median(frames: np.ndarray, max_samples: int = 60) -> np.ndarray:
    """Per-pixel median over (at most ``max_samples`` evenly spaced) frames (T,h,w,3)."""
    idx = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), max_samples)).astype(int))
    return np.median(frames[idx], axis=0).astype(np.uint8)


# ------------------------------------------------------------------- thesis method


def feature_image(img: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 BGR -> (h, w, 5) float32 features (B, G, R, dI/dx, dI/dy)."""
    f = img.astype(np.float32)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) * _GRAD_SCALE
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) * _GRAD_SCALE
    return np.concatenate([f, gx[..., None], gy[..., None]], axis=-1)


def robust_covariance(residuals: np.ndarray, iterations: int = 5, quantile: float = 0.975
                      ) -> np.ndarray:
    """Trimmed covariance of (n, d) zero-mean residuals, robust to a foreground minority.

    Starts from the covariance of the residuals within their per-feature median absolute
    deviation bounds and re-estimates it from the pixels whose squared Mahalanobis
    distance lies below the chi-square ``quantile`` of d degrees of freedom, corrected by
    the consistency factor of a truncated normal (F_d(q) / F_{d+2}(q)), so that Gaussian
    background noise is estimated without bias.
    """
    from scipy.stats import chi2

    r = np.asarray(residuals, np.float64)
    d = r.shape[1]
    mad = 1.4826 * np.median(np.abs(r), axis=0) + 0.5
    keep = np.all(np.abs(r) < 3.0 * mad, axis=1)
    q = chi2.ppf(quantile, d)
    factor = quantile / chi2.cdf(q, d + 2)
    sub = r[keep] if keep.sum() > 10 * d else r
    S = (sub.T @ sub) / len(sub)
    S = S * chi2.cdf(q, d) / chi2.cdf(q, d + 2) if keep.sum() > 10 * d else S
    for _ in range(iterations):
        S = S + 1e-6 * np.eye(d) * max(np.trace(S) / d, 1e-6)
        m2 = np.einsum("ni,ij,nj->n", r, np.linalg.inv(S), r)
        sel = r[m2 < q]
        if len(sel) < 10 * d:
            break
        S = factor * (sel.T @ sel) / len(sel)
    return S + 1e-6 * np.eye(d) * max(np.trace(S) / d, 1e-6)


@dataclass(frozen=True)
class ThesisBackground:
    """The background model of thesis 5.5: mean features (h, w, 5), one 5x5 covariance."""

    mean: np.ndarray
    cov: np.ndarray

    @classmethod
    def fit(cls, background: np.ndarray, frames: np.ndarray, seed: int = 0
            ) -> ThesisBackground:
        """Model from a background image (h, w, 3) and the frames (T, h, w, 3) whose
        residuals give the covariance (a random subsample of all their pixels)."""
        mean = feature_image(background)
        rng = np.random.default_rng(seed)
        T, h, w = frames.shape[:3]
        per = max(1, _SAMPLE_PIXELS // T)
        res = []
        for t in range(T):
            f = feature_image(frames[t]).reshape(-1, 5)
            idx = rng.integers(0, h * w, size=min(per, h * w))
            res.append(f[idx] - mean.reshape(-1, 5)[idx])
        return cls(mean, robust_covariance(np.concatenate(res)))

    def distance(self, frame: np.ndarray) -> np.ndarray:
        """Mahalanobis distance (h, w) of a frame (h, w, 3) to the background."""
        d = feature_image(frame) - self.mean
        L = np.linalg.cholesky(np.linalg.inv(self.cov)).astype(np.float32)
        # z = L^T d per pixel, ||z||^2 = d^T S^-1 d; cv2.transform is ~20x faster than @
        z = cv2.transform(d.reshape(-1, 1, 5), np.ascontiguousarray(L.T))
        z2 = cv2.transform(z * z, np.ones((1, 5), np.float32))
        return np.sqrt(z2).reshape(d.shape[:2])


# ------------------------------------------------------------------------- masks


def _opencv_subtractor(method: str, thr: float, history: int):
    if method == "mog2":
        return cv2.createBackgroundSubtractorMOG2(history=history, varThreshold=thr,
                                                  detectShadows=True)
    return cv2.createBackgroundSubtractorKNN(history=history, dist2Threshold=thr,
                                             detectShadows=True)


def raw_masks(frames: np.ndarray, background: np.ndarray, opts: SilhouetteOptions,
              progress: bool = False, desc: str = "subtract") -> np.ndarray:
    """Foreground (T, h, w) bool before clean-up, by ``opts.method``."""
    from tqdm import tqdm

    out = np.zeros(frames.shape[:3], bool)
    if opts.method == "thesis":
        model = ThesisBackground.fit(background, frames)
        for t in tqdm(range(len(frames)), desc=desc, unit="frame", disable=not progress,
                      leave=False):
            out[t] = model.distance(frames[t]) > opts.thr
        return out
    sub = _opencv_subtractor(opts.method, opts.thr, opts.history)
    # Prime with the background image so that its modes carry the weight of
    # min(history, 200) frames; then the usual single online pass (learning rate
    # 1 / min(frames seen, history)), labelling each frame as it is learned.
    for _ in range(min(opts.history, 200)):
        sub.apply(background, learningRate=-1)
    for t in tqdm(range(len(frames)), desc=desc, unit="frame", disable=not progress,
                  leave=False):
        out[t] = sub.apply(frames[t], learningRate=-1) >= 200  # 255 fg, 127 shadow
    return out


def clean_mask(mask: np.ndarray, opts: SilhouetteOptions) -> np.ndarray:
    """Opening, closing, hole filling and component selection of one (h, w) mask."""
    m = mask.astype(np.uint8)
    if opts.open_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (opts.open_px, opts.open_px))
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    if opts.close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (opts.close_px, opts.close_px))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    if opts.largest:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n > 1:
            areas = stats[1:, cv2.CC_STAT_AREA]
            keep = 1 + np.flatnonzero(areas >= opts.keep_ratio * areas.max())
            m = np.isin(lab, keep).astype(np.uint8)
    if opts.fill_holes:
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        m = np.zeros_like(m)
        cv2.drawContours(m, contours, -1, 1, thickness=cv2.FILLED)
    return m.astype(bool)


def resample_masks(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(T, h, w) bool -> (T, H, W) uint8 at ``size`` = (W, H): area average > 0.5."""
    W, H = size
    out = np.empty((len(masks), H, W), np.uint8)
    for t, m in enumerate(masks):
        if m.shape == (H, W):
            out[t] = m
            continue
        f = cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
        out[t] = f > 0.5
    return out


def extract_masks(frames: np.ndarray, background: np.ndarray | None, opts: SilhouetteOptions,
                  progress: bool = False, desc: str = "subtract") -> np.ndarray:
    """Silhouettes (T, h, w) bool of frames (T, h, w, 3) uint8 at processing resolution.

    Args:
        frames: The video.
        background: Clean plate (h, w, 3) at the same resolution, or None: the temporal
            median of ``frames``.
        opts: Settings.
    """
    if background is None:
        background = temporal_median(frames)
    if background.shape != frames.shape[1:]:
        raise ValueError(f"background: image size {background.shape[:2]} differs from the "
                         f"video's {frames.shape[1:3]}")
    raw = raw_masks(frames, background, opts, progress, desc)
    return np.stack([clean_mask(m, opts) for m in raw])


# ------------------------------------------------------------------------- cameras


def match_camera_to_video(cam, video_size: tuple[int, int], source: str):
    """The camera for a video of ``video_size`` = (W, H).

    Equal size: unchanged. The same aspect ratio (within 0.5 %): scaled with
    ``Camera.resized``. A video at most 16 pixels narrower/shorter (codec padding of the
    calibrated sensor window, e.g. 1088 -> 1080): the image is taken as cropped at the
    right/bottom edge, K unchanged. Anything else is an error.
    """
    from physcap_jax.io.camera import Camera

    W, H = video_size
    if (cam.width, cam.height) == (W, H):
        return cam
    if abs(W / H - cam.width / cam.height) <= 0.005 * (cam.width / cam.height):
        return cam.resized(W, H)
    if 0 <= cam.width - W <= 16 and 0 <= cam.height - H <= 16:
        return Camera(W, H, cam.K, cam.R, cam.t, cam.dist, cam.name)
    raise ValueError(f"{source}: camera size {cam.width}x{cam.height} does not match the "
                     f"video's {W}x{H} (neither a scaling nor a crop of at most 16 px)")


def crop_camera(cam, roi: Sequence[int] | None, out_size: tuple[int, int]):
    """The camera of the ROI (x, y, w, h) of ``cam``'s image, resized to ``out_size``."""
    from physcap_jax.io.camera import Camera

    if roi is not None:
        x, y, w, h = (int(v) for v in roi)
        K = cam.K.copy()
        K[0, 2] -= x
        K[1, 2] -= y
        cam = Camera(w, h, K, cam.R, cam.t, cam.dist, cam.name)
    return cam.resized(*out_size)


def assumed_camera(width: int, height: int, hfov_deg: float, height_m: float):
    """A documented assumption when no calibration is given: a level pinhole camera at
    (0, 0, height_m) looking along world +x (world z up), principal point at the image
    centre, no distortion, horizontal field of view ``hfov_deg``."""
    from physcap_jax.io.camera import Camera

    cam = Camera.look_at((0.0, 0.0, height_m), (1.0, 0.0, height_m), width, height,
                         fov_x_deg=hfov_deg,
                         name=f"assumed: level, hfov {hfov_deg:g} deg, height {height_m:g} m")
    return cam


def output_size(roi_size: tuple[int, int], width: int | None, size: tuple[int, int] | None
                ) -> tuple[int, int]:
    """Working resolution: ``size`` exactly, else ``width`` with the ROI's aspect ratio."""
    if size is not None:
        return int(size[0]), int(size[1])
    w, h = roi_size
    W = int(width)
    return W, max(1, round(h * W / w))


# ------------------------------------------------------------------ the whole command


def overlay(frame: np.ndarray, mask: np.ndarray, label: str | None = None) -> np.ndarray:
    """A BGR frame with a (H', W') mask of any resolution drawn over it (green tint and
    outline), for previews."""
    h, w = frame.shape[:2]
    m = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
    out = frame.copy()
    tint = np.array([60, 220, 60], np.float32)
    out[m] = (0.5 * out[m].astype(np.float32) + 0.5 * tint).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (40, 40, 230), max(1, round(h / 360)), cv2.LINE_AA)
    if label:
        s = max(0.4, h / 900)
        draw_label(out, label, (6, int(20 * s / 0.5)), s)
    return out


def draw_label(img: np.ndarray, text: str, org: tuple[int, int], scale: float,
               ink=(20, 20, 20), halo=(255, 255, 255)) -> None:
    """Dark text with a light halo, drawn in place into a (H, W, 3) uint8 image.

    The halo is the text's own coverage grown by one pixel (a dilation), not the text
    drawn again with a thicker pen: OpenCV's glyph advance grows with the pen thickness,
    so a thicker copy runs ahead of the text and leaves stray glyphs after it.

    Args:
        img: the image (modified).
        text: the label.
        org: bottom-left corner of the text (pixels).
        scale: OpenCV font scale (the pen is about 2 x scale pixels wide).
        ink, halo: BGR colours of the text and its halo.
    """
    th = max(1, int(round(scale * 2)))
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.putText(mask, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 255, th, cv2.LINE_AA)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return
    y0, y1 = max(0, ys.min() - 2), ys.max() + 3
    x0, x1 = max(0, xs.min() - 2), xs.max() + 3
    cover = mask[y0:y1, x0:x1].astype(np.float32) / 255.0
    grown = cv2.dilate(cover, np.ones((3, 3), np.uint8))
    roi = img[y0:y1, x0:x1].astype(np.float32)
    for alpha, colour in ((grown, halo), (cover, ink)):
        roi += alpha[..., None] * (np.asarray(colour, np.float32) - roi)
    img[y0:y1, x0:x1] = np.round(roi).astype(np.uint8)


def preview_tile(frames: Sequence[np.ndarray], masks: Sequence[np.ndarray], height: int,
                 label: str | None = None) -> np.ndarray:
    """Views side by side, each scaled to ``height`` with its mask overlaid."""
    tiles = []
    for v, (f, m) in enumerate(zip(frames, masks)):
        w = max(2, round(f.shape[1] * height / f.shape[0]))
        img = cv2.resize(f, (w, height), interpolation=cv2.INTER_AREA)
        tiles.append(overlay(img, m, f"view {v}" + (f"  {label}" if label else "")))
    out = np.concatenate(tiles, axis=1)
    return out[:, : out.shape[1] // 2 * 2]  # even width for mp4 encoders


def write_preview(path: Path, frames_per_view, masks, fps: float, height: int = 360) -> None:
    """preview.mp4 (mp4v) of the views with the written masks overlaid."""
    T = masks.shape[1]
    first = preview_tile([f[0] for f in frames_per_view], masks[:, 0], height)
    size = (first.shape[1], first.shape[0])
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
    if not wr.isOpened():
        raise RuntimeError(f"{path}: cannot open an mp4 video writer (OpenCV, 'mp4v')")
    try:
        for t in range(T):
            img = preview_tile([f[t] for f in frames_per_view], masks[:, t], height,
                               f"t={t / fps:.2f}s")
            wr.write(img)
    finally:
        wr.release()


def load_camera_arg(path: str | os.PathLike) -> list:
    """Cameras from camera.json / cameras.json or a Qualisys .qca.txt calibration."""
    from physcap_jax.io.camera import import_qualisys, load_cameras

    p = Path(path)
    name = p.name.lower()
    if name.endswith(".qca.txt") or name.endswith(".qca"):
        return import_qualisys(p)
    return load_cameras(p)


def silhouettes_to_capture(videos: Sequence[str | os.PathLike], out: str | os.PathLike, *,
                           camera: str | os.PathLike | None = None,
                           opts: SilhouetteOptions = SilhouetteOptions(),
                           backgrounds: Sequence[str | os.PathLike] | None = None,
                           roi: Sequence[Sequence[int]] | None = None,
                           width: int = 160, size: tuple[int, int] | None = None,
                           fps: float | None = None, start: int = 0,
                           max_frames: int | None = None, init: str | os.PathLike | None = None,
                           hfov_deg: float = 60.0, camera_height: float = 1.6,
                           write_frames: bool = False, preview: bool = True,
                           progress: bool = False) -> dict:
    """Background subtraction of V synchronised videos into a capture directory.

    Args:
        videos: V video files, one per camera.
        out: Capture directory (written atomically).
        camera: camera.json / cameras.json / Calib.qca.txt with V cameras in the order of
            ``videos``; None: the level camera of :func:`assumed_camera` (V = 1 only).
        opts: Background subtraction settings.
        backgrounds: Clean plates, one per video (None: temporal median).
        roi: Per-video (x, y, w, h) (one ROI is used for every video).
        width, size: Working resolution (:func:`output_size`).
        fps: Frame rate (default: the first video's).
        start, max_frames: Frame range.
        init: init.json with the rough first-frame pose to copy in (validated); None
            writes no init.json (the capture then needs one before ``track``).
        hfov_deg, camera_height: The assumed camera when ``camera`` is None.
        write_frames: Also write frames/view<v>/<i>.png at the working resolution.
        preview: Write preview.mp4.
        progress: tqdm bars on stderr.

    Returns:
        Summary dict (views, frames, fps, size, foreground fraction, files, ...).
    """
    from physcap_jax.io.capture import load_init, write_capture

    videos = [Path(v) for v in videos]
    V = len(videos)
    if V < 1:
        raise ValueError("silhouettes: need at least one video")
    for v in videos:
        if not v.is_file():
            raise FileNotFoundError(f"{v}: video file not found")
    cams = None
    if camera is not None:
        cams = load_camera_arg(camera)
        if len(cams) != V:
            raise ValueError(f"{camera}: cameras: {len(cams)} camera(s) for {V} video(s); "
                             f"give one camera per video, in the same order")
    if backgrounds is not None and len(backgrounds) not in (V,):
        raise ValueError(f"--background: {len(backgrounds)} image(s) for {V} video(s)")
    if roi is not None and len(roi) not in (1, V):
        raise ValueError(f"--roi: {len(roi)} ROIs for {V} video(s) (give 1 or {V})")
    if cams is None and V > 1:
        raise ValueError("--camera: several videos need a calibration with one camera each")
    init_joints = load_init(init) if init is not None else None

    for path in videos:  # cheap checks first: nothing is decoded yet
        if path.suffix.lower() in _IMAGE_EXT:
            continue
        cap = open_video(path)
        with _native_stderr_silenced():
            opened = cap.isOpened()
            ok = opened and cap.read()[0]
        cap.release()
        if not ok:
            why = "no frames" if opened else "not a video file OpenCV can open"
            raise ValueError(f"{path}: cannot read video ({why})")
    frames_v, masks_v, cams_out, fps_v, tiles_v = [], [], [], [], []
    out_sz = None
    for v, path in enumerate(videos):
        r = None if roi is None else roi[0 if len(roi) == 1 else v]
        frames, vfps, full = read_video(path, r, opts.proc_width, start, max_frames, progress)
        fps_v.append(vfps)
        bg = None
        if backgrounds is not None:
            bimgs, _, bfull = read_video(backgrounds[v], r, opts.proc_width)
            if bfull != full:
                raise ValueError(f"{backgrounds[v]}: background size {bfull} differs from the "
                                 f"video's {full}")
            bg = bimgs[0]
        if out_sz is None:  # view 0 fixes the working size; other views are resized to it
            out_sz = output_size((r[2], r[3]) if r is not None else full, width, size)
        m = extract_masks(frames, bg, opts, progress, desc=f"subtract view {v}")
        masks_v.append(resample_masks(m, out_sz))
        if cams is None:
            cam = assumed_camera(full[0], full[1], hfov_deg, camera_height)
        else:
            cam = match_camera_to_video(cams[v], full, f"{camera}: camera {v}")
        cams_out.append(crop_camera(cam, r, out_sz))
        if write_frames:
            tiles_v.append(np.stack([cv2.resize(f, out_sz, interpolation=cv2.INTER_AREA)
                                     for f in frames]))
        frames_v.append(frames)
    T = min(len(m) for m in masks_v)
    lengths = sorted({len(m) for m in masks_v})
    if fps is None:
        if not fps_v[0] > 0:
            raise ValueError(f"{videos[0]}: fps: the video has no frame rate; give --fps")
        if any(abs(f - fps_v[0]) > 1e-3 * fps_v[0] for f in fps_v):
            raise ValueError(f"{videos[0]}: fps: views have different frame rates {fps_v}")
        fps = fps_v[0]
    masks = np.stack([m[:T] for m in masks_v])
    frames_v = [f[:T] for f in frames_v]

    def extra(tmp: Path) -> None:
        if preview:
            write_preview(tmp / "preview.mp4", frames_v, masks, fps)

    write_capture(out, cams_out, masks, fps, init_joints,
                  frames=[f[:T] for f in tiles_v] if write_frames else None, extra=extra)
    fg = masks.reshape(V, T, -1).mean(-1)
    return {"views": V, "frames": T, "fps": fps, "size": out_sz, "method": opts.method,
            "fg_fraction": fg.mean(axis=1).tolist(), "empty_frames": int((fg == 0).sum()),
            "init": init_joints is not None, "assumed_camera": cams is None,
            "truncated_from": lengths if len(lengths) > 1 else None, "out": str(out)}
