"""The rig calibration: camera and projector intrinsics, their lens distortion and relative pose.

`RigCalibration` is the one calibration type: the calibrator writes it, the
triangulator and the simulated rig read it. Conventions are OpenCV's:

- Intrinsics are 3x3 pinhole matrices in pixels; pixel centres sit at integer
  coordinates (so the centre of a W-pixel-wide image is at x = W/2 - 0.5).
- Distortion is OpenCV's coefficient vector (k1, k2, p1, p2[, k3, ...]).
- The pose maps a point from the camera frame to the projector frame,
  ``X_projector = R @ X_camera + T``, in millimetres (as `cv2.stereoCalibrate`
  returns with the camera first and the projector second).
- Sizes are (width, height) in pixels.

Files are OpenCV FileStorage YAML, readable by `cv2.FileStorage` in any
language, with `format_version` and `units` so a reader can refuse what it
does not understand instead of guessing.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from facescan.errors import FacescanError

FORMAT_NAME = "facescan-rig-calibration"
FORMAT_VERSION = 1


@dataclass
class RigCalibration:
    """A calibrated projector-camera pair.

    Attributes
    ----------
    camera_matrix, projector_matrix : (3, 3) float64
        Pinhole intrinsics, px.
    camera_dist, projector_dist : (k,) float64
        OpenCV distortion coefficients (k = 4, 5, 8, 12 or 14).
    camera_size, projector_size : (int, int)
        (width, height), px.
    R : (3, 3) float64
        Rotation camera frame -> projector frame.
    T : (3,) float64
        Translation camera frame -> projector frame, mm.
    meta : dict
        Scalars worth keeping (RMS errors, views used, source); numbers and strings only.
    """

    camera_matrix: np.ndarray
    camera_dist: np.ndarray
    camera_size: tuple[int, int]
    projector_matrix: np.ndarray
    projector_dist: np.ndarray
    projector_size: tuple[int, int]
    R: np.ndarray
    T: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("camera_matrix", "projector_matrix", "R"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3, 3) or not np.isfinite(value).all():
                raise FacescanError(f"calibration {name} must be a finite 3x3 matrix, got {value.shape}")
            setattr(self, name, value)
        for name in ("camera_dist", "projector_dist"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if value.size not in (0, 4, 5, 8, 12, 14) or not np.isfinite(value).all():
                raise FacescanError(f"calibration {name} must hold 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {value.size}")
            setattr(self, name, value)
        self.T = np.asarray(self.T, dtype=np.float64).reshape(-1)
        if self.T.shape != (3,) or not np.isfinite(self.T).all():
            raise FacescanError(f"calibration T must be a finite 3-vector in mm, got shape {self.T.shape}")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-3:
            raise FacescanError(f"calibration R is not a rotation (det = {np.linalg.det(self.R):.4f})")
        for name in ("camera_size", "projector_size"):
            value = tuple(int(x) for x in getattr(self, name))
            if len(value) != 2 or min(value) <= 0:
                raise FacescanError(f"calibration {name} must be (width, height) > 0, got {value}")
            setattr(self, name, value)

    @property
    def baseline_mm(self) -> float:
        """Distance between the camera and projector centres, mm."""
        return float(np.linalg.norm(self.R.T @ self.T))

    def check_camera_size(self, width: int, height: int) -> None:
        """Raise if frames of `width` x `height` were not taken by the calibrated camera."""
        if (int(width), int(height)) != self.camera_size:
            raise FacescanError(
                f"frames are {width}x{height} but the calibration is for a {self.camera_size[0]}x"
                f"{self.camera_size[1]} camera: use the calibration of this rig, or recalibrate at this resolution"
            )

    def check_projector_size(self, width: int, height: int) -> None:
        """Raise if patterns of `width` x `height` do not match the calibrated projector."""
        if (int(width), int(height)) != self.projector_size:
            raise FacescanError(
                f"the patterns are for a {width}x{height} projector but the calibration is for "
                f"{self.projector_size[0]}x{self.projector_size[1]}: the pattern spec and the calibration disagree"
            )


def save_calibration(calib: RigCalibration, path: str | Path) -> Path:
    """Write `calib` as OpenCV FileStorage YAML; atomic (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.yaml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("format", FORMAT_NAME)
        fs.write("format_version", FORMAT_VERSION)
        fs.write("units", "mm")
        fs.write("pose_convention", "X_projector = R * X_camera + T")
        fs.write("camera_width", calib.camera_size[0])
        fs.write("camera_height", calib.camera_size[1])
        fs.write("camera_matrix", calib.camera_matrix)
        fs.write("camera_dist", calib.camera_dist.reshape(1, -1))
        fs.write("projector_width", calib.projector_size[0])
        fs.write("projector_height", calib.projector_size[1])
        fs.write("projector_matrix", calib.projector_matrix)
        fs.write("projector_dist", calib.projector_dist.reshape(1, -1))
        fs.write("R", calib.R)
        fs.write("T", calib.T.reshape(3, 1))
        for key, value in sorted(calib.meta.items()):
            if isinstance(value, bool):
                value = int(value)
            if isinstance(value, (int, float, str)):
                fs.write(f"meta_{key}", value)
    finally:
        fs.release()
    os.replace(tmp, path)
    return path


def load_calibration(path: str | Path) -> RigCalibration:
    """Read a calibration written by `save_calibration`, refusing truncated or foreign files."""
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no calibration file at {path}")
    _check_yaml_text(path)
    try:
        return _read_calibration(path)
    except (cv2.error, SystemError, UnicodeDecodeError, ValueError, OverflowError) as error:
        # OpenCV's parser reports a cut or mangled file as any of these.
        message = getattr(error, "msg", None) or str(error)
        raise FacescanError(f"{path} is not a readable OpenCV FileStorage file ({message.strip()[:120]}); "
                            "it may be truncated: recalibrate or restore it") from None


def _check_yaml_text(path: Path) -> None:
    """Refuse a file that cannot be a FileStorage YAML before OpenCV's parser sees it (it may abort on some)."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise FacescanError(f"{path} is not text (byte {error.start} is not UTF-8): not a calibration file; "
                            "recalibrate or restore it") from None
    if not text.lstrip().startswith("%YAML"):
        raise FacescanError(f"{path} does not start with a '%YAML' line: not an OpenCV FileStorage YAML calibration")
    if "\x00" in text:
        raise FacescanError(f"{path} holds NUL bytes: the file is damaged; recalibrate or restore it")


def _read_calibration(path: Path) -> RigCalibration:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise FacescanError(f"{path} could not be opened as OpenCV FileStorage YAML")
        fmt = fs.getNode("format").string()
        if fmt != FORMAT_NAME:
            raise FacescanError(f"{path} is not a facescan rig calibration (format {fmt or 'missing'!r}, "
                                f"expected {FORMAT_NAME!r})")
        version = fs.getNode("format_version")
        if version.empty() or int(version.real()) != FORMAT_VERSION:
            found = "missing" if version.empty() else int(version.real())
            raise FacescanError(f"{path} has calibration format version {found}; this facescan reads version "
                                f"{FORMAT_VERSION}: recalibrate with this version")
        units = fs.getNode("units").string()
        if units != "mm":
            raise FacescanError(f"{path} gives units {units!r}; facescan calibrations are in mm")

        def matrix(name):
            node = fs.getNode(name)
            try:
                value = None if node.empty() else node.mat()
            except cv2.error:
                value = None
            if value is None:
                raise FacescanError(f"{path} lacks '{name}': the file is truncated or incomplete; recalibrate")
            return value

        def integer(name):
            node = fs.getNode(name)
            if node.empty():
                raise FacescanError(f"{path} lacks '{name}': the file is truncated or incomplete; recalibrate")
            return int(node.real())

        meta = {}
        for key in fs.root().keys():
            if key.startswith("meta_"):
                node = fs.getNode(key)
                meta[key[5:]] = node.string() if node.isString() else node.real()
        return RigCalibration(
            camera_matrix=matrix("camera_matrix"), camera_dist=matrix("camera_dist"),
            camera_size=(integer("camera_width"), integer("camera_height")),
            projector_matrix=matrix("projector_matrix"), projector_dist=matrix("projector_dist"),
            projector_size=(integer("projector_width"), integer("projector_height")),
            R=matrix("R"), T=matrix("T"), meta=meta,
        )
    finally:
        fs.release()
