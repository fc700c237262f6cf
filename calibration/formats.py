"""Calibration files from other tools: detect the layout, read it as a `RigCalibration`, refuse what matches none.

Layouts read (each OpenCV FileStorage, XML or YAML; detected by their keys, never guessed):

- ``facescan``: `facescan.calibration.model.save_calibration`'s own file.
- ``slstudio``: SLStudio's calibration.xml: ``Kc``, ``kc`` (camera), ``Kp``,
  ``kp`` (projector), ``Rp``, ``Tp`` (X_projector = Rp X_camera + Tp, mm, as its
  triangulator uses them), with ``frameWidth``/``frameHeight`` and
  ``screenResX``/``screenResY`` and the RMS errors ``cam_error``,
  ``proj_error``, ``stereo_error``.
- ``opencv-stereo``: OpenCV's stereo_calib sample: ``M1``, ``D1``, ``M2``,
  ``D2`` (the camera first, the projector second) and ``R``, ``T``
  (X_second = R X_first + T), either in one file or in intrinsics.yml with
  R and T in an extrinsics file beside it. Its sizes, when the file has none
  (``image_width``/``image_height`` or ``size`` name the first device's), come
  from the capture.

`load_any_calibration` is what ``--calib`` reads.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from facescan.calibration.model import FORMAT_NAME, RigCalibration, load_calibration
from facescan.errors import FacescanError

LAYOUTS = ("facescan", "slstudio", "opencv-stereo")
SLSTUDIO_KEYS = ("Kc", "kc", "Kp", "kp", "Rp", "Tp")
OPENCV_INTRINSIC_KEYS = ("M1", "D1", "M2", "D2")
EXTRINSICS_NAMES = ("extrinsics.yml", "extrinsics.yaml", "extrinsics.xml")


# What OpenCV's FileStorage raises on a malformed or truncated file (the Python binding turns some parser
# failures into SystemError).
_CV_ERRORS = (cv2.error, SystemError)


def _reason(error) -> str:
    text = getattr(error, "msg", None) or str(error.__cause__ or error)
    return text.strip().splitlines()[-1] if text.strip() else type(error).__name__


def _open(path: Path):
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except _CV_ERRORS as error:
        raise FacescanError(f"{path} is not a readable OpenCV FileStorage file ({_reason(error)}): it is truncated, "
                            f"damaged or not a calibration of any layout facescan reads ({', '.join(LAYOUTS)})") from None
    if not fs.isOpened():
        raise FacescanError(f"{path} could not be opened as OpenCV FileStorage (XML or YAML)")
    return fs


def _keys(fs) -> set:
    try:
        root = fs.root()
        return set(root.keys()) if root.isMap() else set()
    except _CV_ERRORS:
        return set()


def _mat(fs, path, name):
    node = fs.getNode(name)
    value = None
    if not node.empty():
        try:
            value = node.mat()
        except _CV_ERRORS:
            value = None
    if value is None:
        raise FacescanError(f"{path} lacks the matrix '{name}': the file is truncated or incomplete")
    return np.asarray(value, np.float64)


def _number(fs, name):
    node = fs.getNode(name)
    return float(node.real()) if node.isReal() or node.isInt() else None


def detect_layout(path: str | Path) -> str:
    """The layout of a calibration file (one of LAYOUTS); FacescanError naming the layouts tried otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no calibration file at {path}")
    fs = _open(path)
    try:
        keys = _keys(fs)
        if "format" in keys and fs.getNode("format").isString() and fs.getNode("format").string() == FORMAT_NAME:
            return "facescan"
        if set(SLSTUDIO_KEYS) <= keys:
            return "slstudio"
        if set(OPENCV_INTRINSIC_KEYS) <= keys:
            return "opencv-stereo"
    finally:
        fs.release()
    raise FacescanError(
        f"{path} matches no calibration layout facescan reads (tried: facescan's YAML with format "
        f"{FORMAT_NAME!r}; SLStudio's calibration.xml with {', '.join(SLSTUDIO_KEYS)}; OpenCV's stereo sample with "
        f"{', '.join(OPENCV_INTRINSIC_KEYS)}, R, T); its keys are {', '.join(sorted(keys)[:8]) or 'none'}")


def _size(value, what, path):
    if value is None:
        raise FacescanError(f"{path} does not say the {what} size: give it (e.g. --camera WxH --projector WxH "
                            "to `facescan calibration convert`, or read it with a capture)")
    return tuple(int(v) for v in value)


def read_slstudio(path: Path, *, camera_size=None, projector_size=None) -> RigCalibration:
    """SLStudio's calibration.xml (module docstring)."""
    fs = _open(path)
    try:
        m = {k: _mat(fs, path, k) for k in SLSTUDIO_KEYS}
        w, h = _number(fs, "frameWidth"), _number(fs, "frameHeight")
        pw, ph = _number(fs, "screenResX"), _number(fs, "screenResY")
        meta = {"source": f"SLStudio calibration {path.name}"}
        for src, dst in (("cam_error", "camera_rms_px"), ("proj_error", "projector_rms_px"),
                         ("stereo_error", "stereo_rms_px")):
            value = _number(fs, src)
            if value is not None:
                meta[dst] = value
    finally:
        fs.release()
    camera = (int(w), int(h)) if w and h else camera_size
    projector = (int(pw), int(ph)) if pw and ph else projector_size
    return RigCalibration(m["Kc"], m["kc"].reshape(-1), _size(camera, "camera", path), m["Kp"], m["kp"].reshape(-1),
                          _size(projector, "projector", path), m["Rp"], m["Tp"].reshape(-1), meta=meta)


def read_opencv_stereo(path: Path, *, camera_size=None, projector_size=None) -> RigCalibration:
    """OpenCV's stereo_calib layout (module docstring): the first device is the camera, the second the projector."""
    fs = _open(path)
    try:
        m = {k: _mat(fs, path, k) for k in OPENCV_INTRINSIC_KEYS}
        keys = _keys(fs)
        if {"R", "T"} <= keys:
            R, T = _mat(fs, path, "R"), _mat(fs, path, "T")
        else:
            R = T = None
        w, h = _number(fs, "image_width"), _number(fs, "image_height")
        if (w is None or h is None) and "size" in keys:
            size = _mat(fs, path, "size").reshape(-1)
            w, h = float(size[0]), float(size[1])
    finally:
        fs.release()
    if R is None:
        beside = [path.with_name(n) for n in EXTRINSICS_NAMES if path.with_name(n).is_file()]
        if not beside:
            raise FacescanError(f"{path} holds M1, D1, M2, D2 but no R and T, and no {' / '.join(EXTRINSICS_NAMES)} "
                                "lies beside it: give the extrinsics too")
        ext = _open(beside[0])
        try:
            R, T = _mat(ext, beside[0], "R"), _mat(ext, beside[0], "T")
        finally:
            ext.release()
    camera = (int(w), int(h)) if w and h else camera_size
    return RigCalibration(m["M1"], m["D1"].reshape(-1), _size(camera, "camera", path), m["M2"], m["D2"].reshape(-1),
                          _size(projector_size, "projector", path), R, T.reshape(-1),
                          meta={"source": f"OpenCV stereo calibration {path.name}"})


def load_any_calibration(path: str | Path, *, camera_size=None, projector_size=None) -> RigCalibration:
    """A `RigCalibration` from a file of any layout in LAYOUTS (detected); sizes fill in what the file lacks."""
    path = Path(path)
    layout = detect_layout(path)
    if layout == "facescan":
        return load_calibration(path)
    if layout == "slstudio":
        return read_slstudio(path, camera_size=camera_size, projector_size=projector_size)
    return read_opencv_stereo(path, camera_size=camera_size, projector_size=projector_size)


def write_slstudio(calib: RigCalibration, path: str | Path) -> Path:
    """Write `calib` as SLStudio's calibration.xml (its keys and float matrices; for tests and foreign rigs)."""
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        dist = lambda d: np.pad(np.asarray(d, np.float64)[:5], (0, max(0, 5 - len(d)))).reshape(5, 1)  # noqa: E731
        fs.write("Kc", calib.camera_matrix.astype(np.float32))
        fs.write("kc", dist(calib.camera_dist).astype(np.float32))
        fs.write("Kp", calib.projector_matrix.astype(np.float32))
        fs.write("kp", dist(calib.projector_dist).astype(np.float32))
        fs.write("Rp", calib.R.astype(np.float32))
        fs.write("Tp", calib.T.reshape(3, 1).astype(np.float32))
        for key, name in (("camera_rms_px", "cam_error"), ("projector_rms_px", "proj_error"),
                          ("stereo_rms_px", "stereo_error")):
            fs.write(name, float(calib.meta.get(key, 0.0)))
        fs.write("frameWidth", int(calib.camera_size[0]))
        fs.write("frameHeight", int(calib.camera_size[1]))
        fs.write("screenResX", int(calib.projector_size[0]))
        fs.write("screenResY", int(calib.projector_size[1]))
    finally:
        fs.release()
    return path
