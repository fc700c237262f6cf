"""Projector-camera calibration from board corners: intrinsics, distortion and stereo pose, with outliers dropped.

The solver works on corner correspondences (`ViewObservation`: each corner's
camera pixel and its decoded projector pixel); turning a capture into one is
the acquisition floor's job (`facescan.acquisition.rig_calibration`).

1. `calibrate_rig`: camera and projector intrinsics (`cv2.calibrateCamera` on
   each), the stereo pose with both fixed (`cv2.stereoCalibrate`), then one
   joint refinement of everything; corners whose residual is an outlier are
   dropped and views whose RMS is an outlier are rejected, each with a reason.
2. `plot_residuals`: a picture of every corner's residual, per view.

RMS figures: `camera_rms_px` and `projector_rms_px` are each device's own
calibration (its board poses free), `stereo_rms_px` the joint fit in which the
projector's board poses follow the camera's through (R, T), over both devices'
corners; all over the corners kept after outlier rejection (the figures over
all corners are kept in the report too).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from facescan.calibration.boards import BoardDetection
from facescan.calibration.model import RigCalibration
from facescan.calibration.projector import ProjectorCorners
from facescan.errors import FacescanError

# Distortion models: name -> cv2 flags. With few views the higher terms are poorly determined and trade
# off against the principal point, so the default keeps k1, k2 and the tangential terms and fixes k3 = 0.
DISTORTION_MODELS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p": cv2.CALIB_FIX_K3,
    "k1k2k3p": 0,
}
DEFAULT_MODEL = "k1k2p"
# "auto" (the default of both devices): with few views a narrow lens's principal point and tangential terms
# are not determined by the data (they trade off against the board poses and bend the triangulated board), so
# below AUTO_FULL_VIEWS views the camera gets k1 k2 with its principal point at the image centre and the
# projector k1 k2 p1 p2. From AUTO_FULL_VIEWS views each device gets k1 k2, plus p1 p2 only when they pay for
# themselves by the Bayesian information criterion: free tangential terms that the corners do not ask for
# (the simulated rig's corners fit k1k2 and k1k2p to the same 0.0001 px) still trade off against the
# principal point by 0.2-0.3 px, enough to raise a face's median error from 0.05 to 0.19 mm.
AUTO_MODEL = "auto"
AUTO_FULL_VIEWS = 5
AUTO_FEW_VIEWS_MODEL = "k1k2:centre"
AUTO_FEW_VIEWS_PROJECTOR_MODEL = "k1k2p"
AUTO_CANDIDATES = ("k1k2", "k1k2p")

MIN_VIEWS = 3                 # fewer views leave focal length and principal point undetermined
MIN_CORNER_FRACTION = 0.5     # a view needs this fraction of its corners decoded in the projector
MIN_CORNERS = 8               # and at least this many
CORNER_OUTLIER_K = 4.0        # corner residual > K robust sigmas (and > the floor) is dropped
CORNER_OUTLIER_FLOOR_PX = 0.5
MAX_CORNER_PASSES = 6         # fit / drop rounds
VIEW_OUTLIER_K = 3.0          # view RMS > K x the median view RMS (and > the floor) is rejected
VIEW_OUTLIER_FLOOR_PX = 1.0
MAX_OUT_OF_RANGE = 0.02       # lit pixels decoding outside the projector: the projector size is wrong
_TERM = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class ViewRejected(FacescanError):
    """One board view cannot be used; the message is the reason."""


@dataclass
class ViewObservation:
    """What calibration needs from one capture of the board.

    Attributes
    ----------
    name : str
        The capture's folder name (for reports).
    detection : BoardDetection
        Camera corners (px) and board points (mm).
    projector : ProjectorCorners
        The same corners in projector px (`ok` marks the decoded ones).
    camera_size, projector_size : (int, int)
        (width, height), px.
    """

    name: str
    detection: BoardDetection
    projector: ProjectorCorners
    camera_size: tuple[int, int]
    projector_size: tuple[int, int]


@dataclass
class ViewReport:
    """Per-view outcome of the calibration.

    Attributes
    ----------
    name : str
    used : bool
    reason : str
        Why the view was rejected ('' if used).
    n_corners, n_kept : int
        Corners detected / kept for the final fit.
    camera_rms_px, projector_rms_px : float
        RMS residual of this view's kept corners in the joint fit.
    camera_residuals, projector_residuals : (n, 2) float64, px
        Per detected corner, reprojected minus observed, under the final fit; NaN
        where the corner has no projector position (None for a rejected view).
    kept : (n,) bool
    """

    name: str
    used: bool
    reason: str = ""
    n_corners: int = 0
    n_kept: int = 0
    camera_rms_px: float = float("nan")
    projector_rms_px: float = float("nan")
    camera_residuals: np.ndarray | None = None
    projector_residuals: np.ndarray | None = None
    kept: np.ndarray | None = None

    def summary(self) -> dict:
        d = {"name": self.name, "used": self.used, "n_corners": self.n_corners, "n_kept": self.n_kept}
        if self.used:
            d.update(camera_rms_px=round(self.camera_rms_px, 4), projector_rms_px=round(self.projector_rms_px, 4))
        else:
            d["reason"] = self.reason
        return d


@dataclass
class CalibrationResult:
    """A calibration and how it was reached.

    Attributes
    ----------
    calibration : RigCalibration
    views : list[ViewReport]
        One per observation given (rejected ones included), plus views rejected before calibration.
    summary : dict
        The JSON summary: camera_rms_px, projector_rms_px, stereo_rms_px, views_used, views_rejected, ...
    observations : list[ViewObservation]
        The observations used (for geometry checks and plots).
    """

    calibration: RigCalibration
    views: list
    summary: dict
    observations: list = field(default_factory=list)




# ------------------------------------------------------------------ stage 1: the rig
def _model_flags(model: str) -> int:
    """cv2 calibration flags of a model name: a `DISTORTION_MODELS` key, optionally with ':centre'
    (principal point fixed at the image centre)."""
    name, _, option = str(model).partition(":")
    if name not in DISTORTION_MODELS or option not in ("", "centre"):
        raise FacescanError(f"unknown distortion model {model!r}: use one of {', '.join(DISTORTION_MODELS)}, "
                            f"optionally with ':centre' to fix the principal point at the image centre "
                            f"(or '{AUTO_MODEL}' for the camera)")
    return DISTORTION_MODELS[name] | (cv2.CALIB_FIX_PRINCIPAL_POINT if option else 0)


def resolve_model(model: str, n_views: int, *, device: str = "camera") -> str | None:
    """The model 'auto' stands for with `n_views` views (None: choose by the data, `choose_model`); others unchanged."""
    if model != AUTO_MODEL:
        return model
    if n_views < AUTO_FULL_VIEWS:
        return AUTO_FEW_VIEWS_MODEL if device == "camera" else AUTO_FEW_VIEWS_PROJECTOR_MODEL
    return None


def choose_model(object_points: list, image_points: list, image_size: tuple[int, int]) -> tuple[str, dict]:
    """The distortion model among AUTO_CANDIDATES with the lowest Bayesian information criterion.

    Parameters
    ----------
    object_points : list of (n_v, 3) float, mm, board frame
    image_points : list of (n_v, 2) float, px, the device's corners
    image_size : (int, int)

    Returns
    -------
    name : str
    scores : dict name -> {'rms_px', 'bic'}
        BIC = N ln(RSS / N) + k ln(N) over the N = 2 x corners residuals, k the free parameters
        (intrinsics and distortion terms plus 6 per view).
    """
    n = 2 * sum(len(p) for p in image_points)
    scores = {}
    for name in AUTO_CANDIDATES:
        flags = _model_flags(name)
        rms = cv2.calibrateCamera(_f32(object_points), _f32(image_points), image_size, None, None, flags=flags,
                                  criteria=_TERM)[0]
        k = 4 + _free_distortion_terms(flags) + 6 * len(image_points)
        rss = max(float(rms) ** 2 * n, 1e-300)
        scores[name] = {"rms_px": round(float(rms), 5), "bic": round(float(n * np.log(rss / n) + k * np.log(n)), 2)}
    return min(scores, key=lambda m: scores[m]["bic"]), scores


def _free_distortion_terms(flags: int) -> int:
    fixed = sum(bool(flags & bit) for bit in (cv2.CALIB_FIX_K1, cv2.CALIB_FIX_K2, cv2.CALIB_FIX_K3))
    return 3 - fixed + (0 if flags & cv2.CALIB_ZERO_TANGENT_DIST else 2)


def _f32(arrays):
    return [np.ascontiguousarray(a, dtype=np.float32) for a in arrays]


def _stereo_fit(obj, cam, proj, camera_size, projector_size, cam_flags, proj_flags, refine):
    """Each device alone, then the stereo pose with fixed intrinsics, then (if `refine`) everything jointly."""
    cam_rms, K, dc, _, _ = cv2.calibrateCamera(_f32(obj), _f32(cam), camera_size, None, None, flags=cam_flags,
                                               criteria=_TERM)
    proj_rms, Kp, dp, _, _ = cv2.calibrateCamera(_f32(obj), _f32(proj), projector_size, None, None,
                                                 flags=proj_flags, criteria=_TERM)
    out = cv2.stereoCalibrateExtended(_f32(obj), _f32(cam), _f32(proj), K, dc, Kp, dp, camera_size,
                                      np.eye(3), np.zeros((3, 1)), flags=cv2.CALIB_FIX_INTRINSIC, criteria=_TERM)
    stereo_rms, K, dc, Kp, dp, R, T = out[:7]
    rvecs, tvecs = out[9], out[10]
    if refine:
        # cv2.stereoCalibrate takes one set of flags for both devices, so the joint refinement holds what
        # either model holds: a fixed principal point stays at each device's own estimate, zeroed
        # tangential or k3 terms are zeroed on both (`joint_fixed` in the summary lists them).
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS | (cam_flags | proj_flags)
        out = cv2.stereoCalibrateExtended(_f32(obj), _f32(cam), _f32(proj), K, dc, Kp, dp, camera_size, R, T,
                                          flags=flags, criteria=_TERM)
        stereo_rms, K, dc, Kp, dp, R, T = out[:7]
        rvecs, tvecs = out[9], out[10]
    return dict(camera_rms=float(cam_rms), projector_rms=float(proj_rms), stereo_rms=float(stereo_rms), K=K,
                dc=dc.ravel(), Kp=Kp, dp=dp.ravel(), R=R, T=T.ravel(), rvecs=rvecs, tvecs=tvecs)


def _residuals(fit, obj, cam, proj):
    """Per-corner (reprojected - observed) residuals, px, in camera and projector, for every view."""
    out = []
    for v, (o, c, p) in enumerate(zip(obj, cam, proj)):
        rv, tv = np.asarray(fit["rvecs"][v], np.float64), np.asarray(fit["tvecs"][v], np.float64).reshape(3, 1)
        pc, _ = cv2.projectPoints(o, rv, tv, fit["K"], fit["dc"])
        Rv = cv2.Rodrigues(rv)[0]
        rp = cv2.Rodrigues(fit["R"] @ Rv)[0]
        tp = fit["R"] @ tv + fit["T"].reshape(3, 1)
        pp, _ = cv2.projectPoints(o, rp, tp, fit["Kp"], fit["dp"])
        out.append((pc.reshape(-1, 2) - c, pp.reshape(-1, 2) - p))
    return out


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) if len(r) else float("nan")


def calibrate_rig(observations: list, *, camera_model: str = AUTO_MODEL, projector_model: str = AUTO_MODEL,
                  refine: bool = True, min_views: int = MIN_VIEWS, reject_outliers: bool = True,
                  rejected: list | None = None) -> CalibrationResult:
    """Calibrate camera, projector and their pose from board observations.

    Parameters
    ----------
    observations : list[ViewObservation]
    camera_model, projector_model : str
        Distortion model names (`DISTORTION_MODELS`, optionally ':centre'), or 'auto' (both defaults):
        below 5 views 'k1k2:centre' for the camera and 'k1k2p' for the projector; from 5 views 'k1k2'
        or 'k1k2p' (k3 = 0), whichever has the lower BIC for that device (`choose_model`, reported in
        summary['model_selection']).
    refine : bool
        After the stereo pose with fixed intrinsics, refine all parameters jointly.
    min_views : int
        Fewest usable views (>= 2; 3 recommended).
    reject_outliers : bool
        Drop outlier corners and reject outlier views (each reported).
    rejected : list[ViewReport] or None
        Views already rejected while observing (kept in the report).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    FacescanError
        Too few usable views, or views of different camera or projector sizes.
    """
    reports = list(rejected or [])
    if min_views < 2:
        raise FacescanError(f"min_views must be at least 2, got {min_views}")
    _check_sizes(observations)
    if len(observations) < min_views:
        raise _too_few(len(observations), min_views, reports)
    camera_size, projector_size = observations[0].camera_size, observations[0].projector_size
    camera_model = resolve_model(camera_model, len(observations), device="camera")
    projector_model = resolve_model(projector_model, len(observations), device="projector")
    selection = {}
    if camera_model is None or projector_model is None:
        # Over every decoded corner (before outlier rejection, which needs a model).
        obj = [o.detection.object_points[o.projector.ok] for o in observations]
        if camera_model is None:
            camera_model, selection["camera"] = choose_model(
                obj, [o.detection.image_points[o.projector.ok] for o in observations], camera_size)
        if projector_model is None:
            projector_model, selection["projector"] = choose_model(
                obj, [o.projector.points[o.projector.ok] for o in observations], projector_size)
    cam_flags, proj_flags = _model_flags(camera_model), _model_flags(projector_model)
    active = list(range(len(observations)))
    keep = [obs.projector.ok.copy() for obs in observations]
    view_reason = {}
    while True:
        # Drop outlier corners until stable (a corner the board's plane or the decoder got wrong
        # pulls every parameter; a handful at most should go).
        for iteration in range(MAX_CORNER_PASSES):
            obj = [observations[v].detection.object_points[keep[v]] for v in active]
            cam = [observations[v].detection.image_points[keep[v]] for v in active]
            proj = [observations[v].projector.points[keep[v]] for v in active]
            fit = _stereo_fit(obj, cam, proj, camera_size, projector_size, cam_flags, proj_flags, refine)
            if (not reject_outliers or iteration == MAX_CORNER_PASSES - 1
                    or not _drop_outlier_corners(fit, observations, active, keep)):
                break
        res_kept = _residuals(fit, obj, cam, proj)
        view_rms = np.array([np.sqrt((np.sum(rc ** 2) + np.sum(rp ** 2)) / (2 * len(rc))) for rc, rp in res_kept])
        if not reject_outliers or len(active) <= min_views:
            break
        median = float(np.median(view_rms))
        worst = int(np.argmax(view_rms))
        if view_rms[worst] <= max(VIEW_OUTLIER_K * median, VIEW_OUTLIER_FLOOR_PX):
            break
        v = active.pop(worst)
        view_reason[v] = (f"{observations[v].name}: RMS outlier ({view_rms[worst]:.2f} px against a median of "
                          f"{median:.2f} px over the views): the board moved during the capture or is bent")
    for v in view_reason:
        reports.append(ViewReport(observations[v].name, False, view_reason[v], observations[v].detection.n))
    # Per-corner residuals of every detected, decoded corner under the final fit (kept or not).
    reports_used = _view_reports(fit, observations, active, keep)
    reports = reports_used + reports
    calib = _to_calibration(fit, camera_size, projector_size)
    # Figures over every decoded corner, before outlier rejection, for an honest comparison.
    all_cam = np.concatenate([r.camera_residuals[np.isfinite(r.projector_residuals[:, 0])] for r in reports_used])
    all_proj = np.concatenate([r.projector_residuals[np.isfinite(r.projector_residuals[:, 0])]
                               for r in reports_used])
    summary = {
        "camera_rms_px": round(fit["camera_rms"], 4),
        "projector_rms_px": round(fit["projector_rms"], 4),
        "stereo_rms_px": round(fit["stereo_rms"], 4),
        "camera_joint_rms_px": round(_rms(np.concatenate([r[0] for r in res_kept])), 4),
        "projector_joint_rms_px": round(_rms(np.concatenate([r[1] for r in res_kept])), 4),
        "camera_joint_rms_all_corners_px": round(_rms(all_cam), 4),
        "projector_joint_rms_all_corners_px": round(_rms(all_proj), 4),
        "views_used": len(active),
        "views_rejected": len(reports) - len(active),
        "corners_used": int(sum(r.n_kept for r in reports_used)),
        "corners_dropped": int(sum(int(np.isfinite(r.projector_residuals[:, 0]).sum()) - r.n_kept
                                   for r in reports_used)),
        "camera_model": camera_model, "projector_model": projector_model, "model_selection": selection,
        "refined": bool(refine),
        "joint_fixed": _flag_names(cam_flags | proj_flags) if refine else [],
        "camera_size": list(camera_size), "projector_size": list(projector_size),
        "camera_fx_px": round(float(calib.camera_matrix[0, 0]), 3),
        "camera_fy_px": round(float(calib.camera_matrix[1, 1]), 3),
        "projector_fx_px": round(float(calib.projector_matrix[0, 0]), 3),
        "projector_fy_px": round(float(calib.projector_matrix[1, 1]), 3),
        "baseline_mm": round(calib.baseline_mm, 3),
        "views": [r.summary() for r in reports],
    }
    calib.meta.update({k: summary[k] for k in ("camera_rms_px", "projector_rms_px", "stereo_rms_px", "views_used",
                                               "views_rejected", "corners_used", "camera_model", "projector_model")})
    calib.meta["source"] = "facescan calibrate"
    return CalibrationResult(calib, reports, summary, [observations[v] for v in active])


_FLAG_NAMES = {cv2.CALIB_FIX_K1: "k1", cv2.CALIB_FIX_K2: "k2", cv2.CALIB_FIX_K3: "k3",
               cv2.CALIB_ZERO_TANGENT_DIST: "p1p2", cv2.CALIB_FIX_PRINCIPAL_POINT: "principal_point"}


def _flag_names(flags: int) -> list:
    """Names of the terms `flags` hold fixed."""
    return [name for bit, name in _FLAG_NAMES.items() if flags & bit]


def _check_sizes(observations: list) -> None:
    cams = {tuple(o.camera_size) for o in observations}
    if len(cams) > 1:
        listing = ", ".join(f"{o.name} {o.camera_size[0]}x{o.camera_size[1]}" for o in observations)
        raise FacescanError(f"the views have different camera image sizes ({listing}): every view must come from "
                            "the same camera at one resolution")
    projs = {tuple(o.projector_size) for o in observations}
    if len(projs) > 1:
        listing = ", ".join(f"{o.name} {o.projector_size[0]}x{o.projector_size[1]}" for o in observations)
        raise FacescanError(f"the views were captured for different projector sizes ({listing}): use one pattern "
                            "set for every view")


def _too_few(n: int, need: int, rejected: list) -> FacescanError:
    why = "; ".join(r.reason for r in rejected) if rejected else "no views were given"
    return FacescanError(f"too few usable board views: {n} (need at least {need}). Rejected: {why}. Capture more "
                         "views of the board at different angles, all fully in view and lit by the patterns")


def _drop_outlier_corners(fit, observations, active, keep) -> bool:
    """Drop corners whose camera or projector residual is an outlier under `fit`; True if any was dropped."""
    obj = [observations[v].detection.object_points[keep[v]] for v in active]
    cam = [observations[v].detection.image_points[keep[v]] for v in active]
    proj = [observations[v].projector.points[keep[v]] for v in active]
    res = _residuals(fit, obj, cam, proj)
    rc = np.concatenate([np.linalg.norm(r[0], axis=1) for r in res])
    rp = np.concatenate([np.linalg.norm(r[1], axis=1) for r in res])
    # Residual norms of 2-D Gaussian errors are Rayleigh: its median is 1.177 sigma.
    lim_c = max(CORNER_OUTLIER_K * np.median(rc) / 1.177, CORNER_OUTLIER_FLOOR_PX)
    lim_p = max(CORNER_OUTLIER_K * np.median(rp) / 1.177, CORNER_OUTLIER_FLOOR_PX)
    changed = False
    for v, r in zip(active, res):
        bad = (np.linalg.norm(r[0], axis=1) > lim_c) | (np.linalg.norm(r[1], axis=1) > lim_p)
        if bad.any() and keep[v].sum() - bad.sum() >= MIN_CORNERS:
            idx = np.flatnonzero(keep[v])[bad]
            keep[v][idx] = False
            changed = True
    return changed


def _view_reports(fit, observations, active, keep) -> list:
    reports = []
    for i, v in enumerate(active):
        obs = observations[v]
        ok = obs.projector.ok
        res = _residuals({**fit, "rvecs": [fit["rvecs"][i]], "tvecs": [fit["tvecs"][i]]},
                         [obs.detection.object_points[ok]], [obs.detection.image_points[ok]],
                         [obs.projector.points[ok]])[0]
        rc = np.full((obs.detection.n, 2), np.nan)
        rp = np.full((obs.detection.n, 2), np.nan)
        rc[ok], rp[ok] = res
        reports.append(ViewReport(obs.name, True, "", obs.detection.n, int(keep[v].sum()), _rms(rc[keep[v]]),
                                  _rms(rp[keep[v]]), rc, rp, keep[v].copy()))
    return reports


def _to_calibration(fit, camera_size, projector_size) -> RigCalibration:
    return RigCalibration(camera_matrix=fit["K"], camera_dist=_five(fit["dc"]), camera_size=camera_size,
                          projector_matrix=fit["Kp"], projector_dist=_five(fit["dp"]), projector_size=projector_size,
                          R=fit["R"], T=fit["T"])


def _five(d: np.ndarray) -> np.ndarray:
    """OpenCV returns 5 (or more) coefficients; keep 5 unless higher terms are non-zero."""
    d = np.asarray(d, np.float64).ravel()
    if d.size > 5 and not np.any(d[5:]):
        d = d[:5]
    return d




# ------------------------------------------------------------------ stage 2: picture
def plot_residuals(result: CalibrationResult, path: str | Path, *, scale: float | None = None) -> Path:
    """PNG of per-corner residuals: one row per used view, camera and projector side by side.

    Arrows start at each corner and point along its residual (reprojected - observed), magnified by
    `scale` (default: so the largest arrow is a tenth of the image); dropped corners are red crosses.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    used = [r for r in result.views if r.used]
    obs = {o.name: o for o in result.observations}
    calib = result.calibration
    fig, axes = plt.subplots(len(used), 2, figsize=(11, 4.2 * len(used)), squeeze=False)
    biggest = max(np.nanmax(np.linalg.norm(np.vstack([r.camera_residuals, r.projector_residuals]), axis=1))
                  for r in used)
    for row, report in enumerate(used):
        o = obs[report.name]
        for col, (label, points, res, size) in enumerate((
                ("camera", o.detection.image_points, report.camera_residuals, calib.camera_size),
                ("projector", o.projector.points, report.projector_residuals, calib.projector_size))):
            ax = axes[row, col]
            s = scale or 0.1 * max(size) / max(biggest, 1e-9)
            k, d = report.kept, np.isfinite(res[:, 0]) & ~report.kept
            ax.quiver(points[k, 0], points[k, 1], s * res[k, 0], s * res[k, 1], angles="xy", scale_units="xy",
                      scale=1, color="tab:blue", width=0.004)
            ax.plot(points[d, 0], points[d, 1], "x", color="tab:red", ms=7, label="dropped")
            ax.set_xlim(0, size[0])
            ax.set_ylim(size[1], 0)
            ax.set_aspect("equal")
            rms = report.camera_rms_px if col == 0 else report.projector_rms_px
            ax.set_title(f"{report.name}: {label}, RMS {rms:.3f} px (arrows x{s:.0f})", fontsize=9)
    s = result.summary
    fig.suptitle(f"camera {s['camera_rms_px']:.3f} px, projector {s['projector_rms_px']:.3f} px, "
                 f"stereo {s['stereo_rms_px']:.3f} px; {s['views_used']} views used, "
                 f"{s['views_rejected']} rejected", fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
    return path
