"""Capture directories: the frames a rig photographed, the pattern spec, and optional calibration and truth.

Layout (written by the simulated rig, the calibration target and a real rig alike)::

    CAPTURE_DIR/
      capture.json      {"format": "facescan-capture", "format_version": 1,
                         "patterns": <PatternSpec.to_dict()>,
                         "camera": {"width": W, "height": H, "bit_depth": 16[, "gamma": 1.0]},
                         "frames": ["frame_000.png", ...],      # one per pattern, in spec order
                         "frame_roles": ["gray_col_00", ...],   # spec.frame_names(), checked on read
                         "meta": {...}}
      frame_000.png ... grayscale PNG (16-bit; 8-bit accepted), linear unless camera.gamma != 1
      calibration.yaml  optional RigCalibration (OpenCV FileStorage YAML)
      ground_truth.npz  optional: depth (H, W) float32 mm along camera z, points (H, W, 3) float32 mm
                        camera frame, mask (H, W) bool (pixel sees the object)

`read_capture` also reads folders from other tools that have no capture.json,
when told their pattern set: ``patterns="opencv-graycode:1024x768"`` reads a
folder like ``procam-graycode/capture_0`` (graycode_00.png .. graycode_41.png,
OpenCV GrayCodePattern order, then white, then black) and
``patterns="slstudio-gray:1824x1140"`` one of SLStudio's (frameSeq_0.bmp ..
frameSeq_11.bmp), taking the image files (any type OpenCV reads, 8 or 16 bit)
in natural name order, or those an explicit list or glob names.
A capture.json's ``frame_roles`` may list the spec's frames in any order
(reference frames first or last, say): the frames are read in that order.

Reading checks what can be checked from the pixels, so a broken capture is
refused with the reason instead of decoding into garbage: the frame count
against the spec, equal frame sizes, that the white frame is brighter than the
black one, that each Gray (pattern, inverse) pair is complementary
(pattern + inverse = white + black on lit pixels, which a swapped or missing
frame breaks), and that the capture is neither black nor saturated.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from facescan.acquisition.patterns import PatternSpec, parse_patterns
from facescan.calibration.model import RigCalibration, load_calibration, save_calibration
from facescan.errors import FacescanError

CAPTURE_FORMAT = "facescan-capture"
CAPTURE_VERSION = 1
CAPTURE_JSON = "capture.json"
CALIBRATION_FILE = "calibration.yaml"
GROUND_TRUTH_FILE = "ground_truth.npz"

# A pixel is "lit" when white - black exceeds this (fraction of full scale).
LIT_THRESHOLD = 0.02
# Fewer lit pixels than this fraction of the image: the projector did not reach the camera.
MIN_LIT_FRACTION = 0.001
# More of the lit pixels than this at full scale in the white frame: overexposed.
MAX_SATURATED_FRACTION = 0.5
SATURATION_LEVEL = 0.995
# Median over lit pixels of |pattern + inverse - white - black| / (white - black) above this:
# the two frames are not a complementary pair (a frame is missing, swapped or from another capture).
MAX_PAIR_MISMATCH = 0.25


@dataclass
class Capture:
    """A loaded capture.

    Attributes
    ----------
    frames : (K, H, W) float32
        Camera images in spec order, linear, in [0, 1].
    spec : PatternSpec
    calibration : RigCalibration or None
        From calibration.yaml, if the capture holds one.
    ground_truth : dict or None
        'depth' (H, W) float32 mm, 'points' (H, W, 3) float32 mm camera frame, 'mask' (H, W) bool.
    meta : dict
    path : Path or None
        Where it was read from.
    """

    frames: np.ndarray
    spec: PatternSpec
    calibration: RigCalibration | None = None
    ground_truth: dict | None = None
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def camera_size(self) -> tuple[int, int]:
        """(width, height), px."""
        return (int(self.frames.shape[2]), int(self.frames.shape[1]))


# ------------------------------------------------------------------ checks
def check_frames(frames: np.ndarray, spec: PatternSpec, *, source: str = "capture", order: bool = True) -> None:
    """Raise FacescanError if `frames` (K, H, W) in [0, 1] cannot be a capture of `spec`.

    Checks the count, that white is brighter than black, black or saturated
    captures, that every Gray (pattern, inverse) pair is complementary, and
    (`order`) the frame order (`facescan.acquisition.frame_order`).
    """
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise FacescanError(f"{source}: frames must be a (K, H, W) stack of grayscale images, got shape {frames.shape}")
    if len(frames) != spec.n_frames:
        raise FacescanError(
            f"{source}: {len(frames)} frames but the pattern spec ({spec.name or 'unnamed'}, projector "
            f"{spec.projector_width}x{spec.projector_height}) has {spec.n_frames}: frames are missing or the "
            "pattern spec does not belong to this capture")
    if not np.isfinite(frames).all():
        raise FacescanError(f"{source}: frames contain NaN or infinite values")
    if order:
        from facescan.acquisition.frame_order import check_frame_order

        check_frame_order(frames, spec, source=source)
    if spec.references:
        white = frames[spec.white_index].astype(np.float32)
        black = frames[spec.black_index].astype(np.float32)
        contrast = white - black
        if float(white.mean()) <= float(black.mean()):
            raise FacescanError(
                f"{source}: the white frame (#{spec.white_index}, mean {white.mean():.3f}) is not brighter than the "
                f"black frame (#{spec.black_index}, mean {black.mean():.3f}): the frames are out of order or the "
                "projector was off")
        brightest = white
    else:
        from facescan.acquisition.decoding import phase_shadow

        contrast = phase_shadow(frames.astype(np.float32, copy=False), spec)
        brightest = frames[spec.phase_indices("columns" if spec.phase_sets("columns") else "rows")].max(axis=0)
        black = None
    lit = contrast > LIT_THRESHOLD
    if lit.mean() < MIN_LIT_FRACTION:
        raise FacescanError(
            f"{source}: the capture is black: only {lit.mean():.2%} of the pixels brighten under the projector "
            f"(max contrast {contrast.max():.4f}); check the projector, the lens cap and the exposure")
    saturated = (brightest >= SATURATION_LEVEL) & lit
    if saturated.sum() > MAX_SATURATED_FRACTION * lit.sum() or \
            (black is not None and float((black >= SATURATION_LEVEL).mean()) > 0.5):
        raise FacescanError(
            f"{source}: the capture is saturated ({saturated.sum() / lit.sum():.0%} of the lit pixels are at full "
            "scale in the brightest frame): shorten the exposure or dim the projector")
    if spec.references and spec.inverse_frames:
        # A fixed subsample of the lit pixels is plenty for a median and keeps the check cheap.
        flat = np.flatnonzero(lit)
        sample = flat[:: max(1, len(flat) // 100_000)]
        c = contrast.ravel()[sample]
        w_plus_b = (white + black).ravel()[sample]
        for axis in ("columns", "rows"):
            for bit, (i, j) in enumerate(spec.gray_pairs(axis)):
                mismatch = np.abs(frames[i].ravel()[sample] + frames[j].ravel()[sample] - w_plus_b) / c
                med = float(np.median(mismatch))
                if med > MAX_PAIR_MISMATCH:
                    raise FacescanError(
                        f"{source}: frames #{i} and #{j} should be the Gray {axis} bit {bit} pattern and its "
                        f"inverse, but they are not complementary (median |pattern + inverse - white - black| = "
                        f"{med:.2f} of the white-black contrast): frames are out of order, missing or from another "
                        "capture")

def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


# Image types a foreign folder's frames may have (what OpenCV reads).
IMAGE_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".jpg", ".jpeg", ".jp2", ".webp")


def _read_image(path: Path) -> np.ndarray:
    """(H, W) float32 in [0, 1] from an 8- or 16-bit (or float in [0, 1]) grayscale or colour (averaged) image."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FacescanError(f"{path} could not be read as an image: the file is missing, truncated or of a type "
                            "OpenCV does not read")
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2).astype(img.dtype)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    if img.dtype in (np.float32, np.float64) and np.nanmin(img) >= 0.0 and np.nanmax(img) <= 1.0:
        return img.astype(np.float32)
    raise FacescanError(f"{path} has pixel type {img.dtype}; expected 8- or 16-bit grayscale (or float in [0, 1])")


def _stack(paths: list[Path], source: str) -> np.ndarray:
    images = []
    for p in paths:
        if not p.is_file():
            raise FacescanError(f"{source}: frame {p.name} is missing: the capture is incomplete")
        images.append(_read_image(p))
    sizes = {im.shape for im in images}
    if len(sizes) > 1:
        first = images[0].shape
        odd = next(p.name for p, im in zip(paths, images) if im.shape != first)
        raise FacescanError(f"{source}: frames have different sizes ({paths[0].name} is {first[1]}x{first[0]}, "
                            f"{odd} is not): every frame must come from the same camera at one resolution")
    return np.stack(images)


def _resolve_spec(patterns) -> PatternSpec | None:
    if patterns is None or isinstance(patterns, PatternSpec):
        return patterns
    if isinstance(patterns, dict):
        return PatternSpec.from_dict(patterns)
    return parse_patterns(str(patterns))


# ------------------------------------------------------------------ reading
def read_capture(directory: str | Path, *, patterns=None, check: bool = True, frames=None) -> Capture:
    """Load a capture directory (see module docstring).

    Parameters
    ----------
    directory : path
        A facescan capture directory, or a folder of frames from another tool
        (then `patterns` is required).
    patterns : PatternSpec, str or None
        The pattern set, e.g. ``"opencv-graycode:1024x768"``; required when the
        folder has no capture.json, and if given for a facescan capture it must
        equal the stored spec.
    check : bool
        Run `check_frames` (default True).
    frames : list of str, str or None
        A foreign folder's frames: their file names in pattern order, or a glob
        (e.g. ``"frameSeq_*.bmp"``) taken in natural name order. Default: every
        image file of the folder, in natural order (of one image type, if the
        folder mixes them and one type has the right count).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FacescanError(f"no capture at {directory}: not a directory")
    given = _resolve_spec(patterns)
    index = directory / CAPTURE_JSON
    source = str(directory)
    if index.is_file():
        try:
            doc = json.loads(index.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise FacescanError(f"{index} is not valid JSON ({error}): the capture index is corrupt") from None
        if not isinstance(doc, dict):
            raise FacescanError(f"{index} holds a JSON {type(doc).__name__}, not the capture index object: the "
                                "capture index is corrupt or not facescan's")
        if doc.get("format") != CAPTURE_FORMAT:
            raise FacescanError(f"{index} has format {doc.get('format')!r}, expected {CAPTURE_FORMAT!r}")
        if doc.get("format_version") != CAPTURE_VERSION:
            raise FacescanError(f"{index} has format_version {doc.get('format_version')!r}; this facescan reads "
                                f"version {CAPTURE_VERSION}")
        spec = PatternSpec.from_dict(doc.get("patterns"))
        names = doc.get("frames")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise FacescanError(f"{index} lacks the 'frames' list of file names")
        if len(names) != spec.n_frames:
            raise FacescanError(f"{source}: capture.json lists {len(names)} frames but its pattern spec has "
                                f"{spec.n_frames}: the pattern spec does not match the frames")
        roles = doc.get("frame_roles")
        if roles is not None and (not isinstance(roles, list) or not all(isinstance(r, str) for r in roles)):
            raise FacescanError(f"{index}: 'frame_roles' must be a list of frame names (e.g. "
                                f"{spec.frame_names()[0]!r}), got {str(roles)[:60]}")
        if roles is not None and list(roles) != spec.frame_names():
            if sorted(roles) == sorted(spec.frame_names()) and len(set(roles)) == len(roles):
                # Explicit roles in another order: the frames were taken in that order.
                spec = replace(spec, order=tuple(roles))
            else:
                bad = next((k for k, (a, b) in enumerate(zip(roles, spec.frame_names())) if a != b),
                           min(len(roles), spec.n_frames))
                raise FacescanError(f"{source}: frame #{bad} is recorded as "
                                    f"{roles[bad] if bad < len(roles) else 'nothing'!r}, which is not a frame of the "
                                    f"pattern spec (it expects {', '.join(spec.frame_names()[:3])}, ...): "
                                    "frame_roles must name each of the spec's frames once")
        if given is not None and given != spec and replace(given, order=()) != replace(spec, order=()):
            raise FacescanError(f"{source}: the capture was taken with pattern set {spec.name or spec} "
                                f"but {patterns!r} was given: drop --patterns or use the capture's own")
        frames_ = _stack([directory / n for n in names], source)
        cam = doc.get("camera", {})
        if not isinstance(cam, dict):
            raise FacescanError(f"{index}: 'camera' must be an object (width, height, bit_depth, gamma)")
        gamma = _number(cam.get("gamma", 1.0), index, "camera.gamma", low=0.05, high=20.0)
        if gamma != 1.0:
            frames_ = np.power(frames_, gamma, dtype=np.float32)
        if "width" in cam and "height" in cam and (_number(cam["width"], index, "camera.width"),
                                                   _number(cam["height"], index, "camera.height")) != \
                (frames_.shape[2], frames_.shape[1]):
            raise FacescanError(f"{source}: capture.json says the camera is {cam['width']}x{cam['height']} but the "
                                f"frames are {frames_.shape[2]}x{frames_.shape[1]}: wrong size")
        meta = doc.get("meta", {})
        if not isinstance(meta, dict):
            raise FacescanError(f"{index}: 'meta' must be an object, got a {type(meta).__name__}")
        meta = dict(meta)
    else:
        if given is None:
            raise FacescanError(
                f"{source} has no {CAPTURE_JSON}: it is not a facescan capture. If it holds frames from another "
                "tool, name their pattern set, e.g. --patterns opencv-graycode:1024x768 (see facescan reconstruct "
                "--help for every preset)")
        paths = foreign_frames(directory, given, frames)
        spec = given
        frames_ = _stack(paths, source)
        meta = {"source": source, "files": [p.name for p in paths]}
    if check:
        check_frames(frames_, spec, source=source)
    calibration = None
    if (directory / CALIBRATION_FILE).is_file():
        calibration = load_calibration(directory / CALIBRATION_FILE)
        check_calibration(calibration, frames_.shape[2], frames_.shape[1], spec)
    ground_truth = None
    if (directory / GROUND_TRUTH_FILE).is_file():
        ground_truth = _read_ground_truth(directory / GROUND_TRUTH_FILE, frames_.shape[1:])
    return Capture(frames_, spec, calibration, ground_truth, meta, directory)


def foreign_frames(directory: Path, spec: PatternSpec, frames=None) -> list[Path]:
    """The frame files of a folder without capture.json, in pattern order (see `read_capture`)."""
    source = str(directory)
    if isinstance(frames, (list, tuple)):
        paths = [directory / str(n) for n in frames]
    else:
        if frames is not None:
            paths = sorted((p for p in directory.glob(str(frames)) if p.is_file()), key=_natural_key)
            what = f"files matching {frames!r}"
        else:
            images = [p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
            by_type = {}
            for p in images:
                by_type.setdefault(p.suffix.lower().replace(".tiff", ".tif").replace(".jpeg", ".jpg"), []).append(p)
            fitting = [group for group in by_type.values() if len(group) == spec.n_frames]
            paths = sorted(fitting[0] if len(by_type) > 1 and len(fitting) == 1 else images, key=_natural_key)
            kinds = "/".join(sorted(k.lstrip(".").upper() for k in by_type)) or "image"
            what = f"{kinds} frames"
        if len(paths) != spec.n_frames:
            parts = []
            if spec.references:
                parts.append("white, black")
            if spec.column_bits or spec.row_bits:
                per = 2 if spec.inverse_frames else 1
                parts.append(f"{per * spec.column_bits} column + {per * spec.row_bits} row Gray images")
            if spec.phase_steps:
                n_phase = spec.n_frames - (2 if spec.references else 0) - \
                    (2 if spec.inverse_frames else 1) * (spec.column_bits + spec.row_bits)
                parts.append(f"{n_phase} phase images")
            raise FacescanError(
                f"{source}: {len(paths)} {what} but pattern set {spec.name or 'given'} has {spec.n_frames} "
                f"({', '.join(parts)}): frames are missing or the pattern set is wrong")
    return paths


def check_calibration(calib: RigCalibration, width: int, height: int, spec: PatternSpec) -> None:
    """Raise FacescanError if `calib` is not for a `width` x `height` camera and `spec`'s projector."""
    calib.check_camera_size(width, height)
    calib.check_projector_size(spec.projector_width, spec.projector_height)


def _number(value, index: Path, field: str, *, low: float = 0.0, high: float = math.inf) -> float:
    """A numeric field of capture.json, or one clear error naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low < value < high):
        raise FacescanError(f"{index}: '{field}' must be a number in ({low:g}, {high:g}), got {value!r}")
    return float(value)


def _read_ground_truth(path: Path, shape: tuple[int, int]) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            gt = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise FacescanError(f"{path} could not be read ({error}): the ground truth is corrupt") from None
    H, W = shape
    expected = {"depth": (H, W), "points": (H, W, 3), "mask": (H, W)}
    for key, shp in expected.items():
        if key not in gt:
            raise FacescanError(f"{path} lacks '{key}': ground truth needs depth, points and mask")
        if gt[key].shape != shp:
            raise FacescanError(f"{path}: '{key}' has shape {gt[key].shape}, the frames need {shp}")
    gt["mask"] = gt["mask"].astype(bool)
    return gt


# ------------------------------------------------------------------ writing
def write_capture(directory: str | Path, frames: np.ndarray, spec: PatternSpec, *,
                  calibration: RigCalibration | None = None, ground_truth: dict | None = None,
                  meta: dict | None = None, bit_depth: int = 16, overwrite: bool = False) -> Path:
    """Write a capture directory atomically (a temporary sibling directory, then rename).

    Parameters
    ----------
    frames : (K, H, W) float
        Linear camera images in [0, 1] (clipped), K = spec.n_frames.
    spec : PatternSpec
    calibration : RigCalibration, optional
        Saved as calibration.yaml; must match the frame size and the projector.
    ground_truth : dict, optional
        'depth' (H, W) mm, 'points' (H, W, 3) mm, 'mask' (H, W) bool.
    meta : dict, optional
        JSON-serialisable facts (rig, subject, exposure...).
    bit_depth : {16, 8}
    overwrite : bool
        Replace an existing capture at `directory` (otherwise refuse, so nothing is lost).
    """
    directory = Path(directory)
    frames = np.asarray(frames, dtype=np.float32)
    if frames.ndim != 3 or len(frames) != spec.n_frames:
        raise FacescanError(f"write_capture needs {spec.n_frames} frames (K, H, W) for this spec, got shape "
                            f"{frames.shape}")
    if not np.isfinite(frames).all():
        raise FacescanError("write_capture: frames contain NaN or infinite values")
    if bit_depth not in (8, 16):
        raise FacescanError(f"bit_depth must be 8 or 16, got {bit_depth}")
    K, H, W = frames.shape
    if calibration is not None:
        check_calibration(calibration, W, H, spec)
    if directory.exists() and any(directory.iterdir()) and not overwrite:
        raise FacescanError(f"{directory} exists and is not empty: choose a new folder or pass overwrite=True")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.partial-", dir=directory.parent))
    try:
        scale, dtype = (65535.0, np.uint16) if bit_depth == 16 else (255.0, np.uint8)
        names = [f"frame_{k:03d}.png" for k in range(K)]
        for name, img in zip(names, frames):
            q = np.rint(np.clip(img, 0.0, 1.0) * scale).astype(dtype)
            if not cv2.imwrite(str(tmp / name), q):
                raise FacescanError(f"could not write {tmp / name}")
        doc = {"format": CAPTURE_FORMAT, "format_version": CAPTURE_VERSION, "patterns": spec.to_dict(),
               "camera": {"width": W, "height": H, "bit_depth": bit_depth}, "frames": names,
               "frame_roles": spec.frame_names(), "meta": dict(meta or {})}
        (tmp / CAPTURE_JSON).write_text(json.dumps(doc, indent=1))
        if calibration is not None:
            save_calibration(calibration, tmp / CALIBRATION_FILE)
        if ground_truth is not None:
            gt = {"depth": np.asarray(ground_truth["depth"], np.float32),
                  "points": np.asarray(ground_truth["points"], np.float32),
                  "mask": np.asarray(ground_truth["mask"], bool)}
            for key, shp in (("depth", (H, W)), ("points", (H, W, 3)), ("mask", (H, W))):
                if gt[key].shape != shp:
                    raise FacescanError(f"ground truth '{key}' has shape {gt[key].shape}, frames need {shp}")
            np.savez_compressed(tmp / GROUND_TRUTH_FILE, **gt)
        replace_directory(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def replace_directory(tmp: Path, directory: Path) -> None:
    """Put the finished folder `tmp` at `directory`, replacing what was there only once `tmp` is complete."""
    if directory.exists():
        old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
        directory.rename(old)
        tmp.rename(directory)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(directory)


# ------------------------------------------------- synthetic captures (test double)
def example_calibration(camera_size: tuple[int, int] = (640, 480), *, distortion: bool = True) -> RigCalibration:
    """A plausible face-scanner rig: 1024x768 projector 200 mm right of the camera, converging at ~600 mm.

    For tests and benchmarks that need a known calibration without the
    Mitsuba rig. Focal lengths scale with the camera width (fx = 1.6 W).
    """
    import cv2 as _cv2

    W, H = camera_size
    f = 1.6 * W
    Kc = np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1.0]])
    Kp = np.array([[1600.0, 0, 511.5], [0, 1600.0, 383.5], [0, 0, 1.0]])
    # The projector sits at +200 mm x and looks back toward the camera axis (yaw about 18 deg).
    R = _cv2.Rodrigues(np.array([0.0, np.arctan2(200.0, 600.0), 0.0]))[0]
    C = np.array([200.0, 0.0, 0.0])
    dc = np.array([-0.08, 0.05, 0.0008, -0.0005, 0.0]) if distortion else np.zeros(5)
    dp = np.array([0.03, -0.02, 0.0003, 0.0002, 0.0]) if distortion else np.zeros(5)
    return RigCalibration(Kc, dc, (W, H), Kp, dp, (1024, 768), R, -R @ C, meta={"source": "example"})


def _ray_sphere(rays, origin, centre, radius):
    """Nearest positive t with |origin + t ray - centre| = radius (rays (n, 3)), inf if none."""
    oc = origin - centre
    a = np.einsum("ij,ij->i", rays, rays)
    b = 2 * rays @ oc
    c = oc @ oc - radius ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        sq = np.sqrt(disc)
        t1 = (-b - sq) / (2 * a)
        t2 = (-b + sq) / (2 * a)
    t = np.where(t1 > 1e-9, t1, np.where(t2 > 1e-9, t2, np.inf))
    return np.where(disc >= 0, t, np.inf)


def simulate_capture(calib: RigCalibration, spec: PatternSpec, *, plane=((0.0, 0.0, 1.0), 700.0),
                     sphere=None, albedo: float = 0.7, ambient: float = 0.03, noise: float = 0.004,
                     supersample: int = 2, rng=None) -> Capture:
    """Frames of an analytic scene lit by `spec` through `calib` (a test double of a camera, not a renderer).

    Each camera pixel is sampled `supersample`^2 times; each sample's ray meets
    the scene (a sphere, if given, in front of a plane), the hit point is
    projected into the projector (with its distortion) and the pattern is read
    there bilinearly; points the sphere hides from the projector are in shadow.
    Intensity = albedo * (pattern + ambient) + Gaussian noise, clipped to [0, 1].

    Parameters
    ----------
    plane : ((3,) normal, offset mm)
        Background plane n . X = offset in the camera frame, or None.
    sphere : ((3,) centre mm, radius mm) or None
        The object; without it the plane is the object.

    Returns
    -------
    Capture with ground truth (points and depth at pixel centres, mask = pixel sees the object)
    and the calibration.
    """
    import cv2 as _cv2

    from facescan.acquisition.patterns import generate_patterns
    from facescan.acquisition.triangulation import camera_rays

    rng = np.random.default_rng(rng)
    W, H = calib.camera_size
    patterns = generate_patterns(spec)
    proj_centre = -calib.R.T @ calib.T
    rvec = _cv2.Rodrigues(calib.R)[0]

    def hit(pix):
        rays = camera_rays(calib, pix)
        t_plane = np.full(len(rays), np.inf)
        if plane is not None:
            n, d = np.asarray(plane[0], float), float(plane[1])
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = d / (rays @ n)
            t_plane = np.where(tp > 0, tp, np.inf)
        t_obj = _ray_sphere(rays, np.zeros(3), np.asarray(sphere[0], float), float(sphere[1])) \
            if sphere is not None else t_plane
        t = np.minimum(t_plane, t_obj)
        points = t[:, None] * rays
        on_object = np.isfinite(t_obj) & (t_obj <= t_plane)
        lit = np.isfinite(t)
        if sphere is not None:
            # A point is in shadow if the sphere lies between it and the projector.
            to_point = points - proj_centre
            ts = _ray_sphere(np.nan_to_num(to_point), proj_centre, np.asarray(sphere[0], float), float(sphere[1]))
            lit &= ~(ts < 1 - 1e-6)
        return points, on_object, lit

    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    frames = np.zeros((spec.n_frames, H, W), np.float32)
    for dy in offsets:
        for dx in offsets:
            pix = np.stack([(xx + dx).ravel(), (yy + dy).ravel()], 1)
            points, _, lit = hit(pix)
            uv, _ = _cv2.projectPoints(np.nan_to_num(points).reshape(-1, 1, 3), rvec, calib.T,
                                       calib.projector_matrix, calib.projector_dist)
            uv = uv.reshape(H, W, 2).astype(np.float32)
            uv[~lit.reshape(H, W)] = -10.0   # outside the projector: no light
            for k in range(spec.n_frames):
                frames[k] += _cv2.remap(patterns[k], uv[..., 0], uv[..., 1], _cv2.INTER_LINEAR,
                                        borderMode=_cv2.BORDER_CONSTANT, borderValue=0.0)
    frames /= supersample ** 2
    frames = albedo * (frames + ambient) + rng.normal(0.0, noise, frames.shape).astype(np.float32)
    frames = np.clip(frames, 0.0, 1.0).astype(np.float32)
    pix = np.stack([xx.ravel(), yy.ravel()], 1)
    points, on_object, _ = hit(pix)
    points = points.reshape(H, W, 3)
    mask = on_object.reshape(H, W) & np.isfinite(points).all(2)
    gt = {"points": np.where(mask[..., None], points, np.nan).astype(np.float32),
          "depth": np.where(mask, points[..., 2], np.nan).astype(np.float32), "mask": mask}
    return Capture(frames, spec, calib, gt, {"source": "simulate_capture", "noise": noise})
