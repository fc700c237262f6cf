"""A calibration target for the simulated rig: a printed planar board in several poses, rendered as captures.

The board is a rectangle mesh (two triangles) carrying its printed face as a
texture (`facescan.calibration.boards.render_board`: ChArUco by default, or a plain
chessboard), placed in front of H7's Mitsuba rig (`facescan.sim.mitsuba_rig`) in a
spread of tilts and distances, and lit by the full pattern set. Each pose is
written as an ordinary capture directory (`facescan.acquisition.capture.write_capture`),
so `facescan calibrate` reads it like a real one; the exact calibration of the
rig is saved beside them, never inside the captures, so a calibration can
only be checked against it, not read from it::

    OUT/
      target.json              board, poses (rotation, translation board -> camera), rig, settings
      true_calibration.yaml    the rig's exact RigCalibration
      pose_00/ ... pose_NN/    capture directories (frames, capture.json, ground_truth.npz)

Board frame (as in `facescan.calibration.boards`): x along the printed rows, y down,
z = 0 on the board, mm; the printed face looks along -z, toward the camera
when the board is not rotated.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facescan.geometry.surface import Surface
from facescan.calibration.boards import BoardSpec, board_origin_mm, parse_board, render_board
from facescan.calibration.model import save_calibration
from facescan.errors import FacescanError

DEFAULT_BOARD = "charuco:7x9:30:18:DICT_4X4_50"
TARGET_JSON = "target.json"
TRUTH_FILE = "true_calibration.yaml"
TEXTURE_PX_PER_MM = 8.0
MARGIN_MM = 10.0
# Printed reflectance: matte black ink and white paper (not 0 and 1, as no print is).
INK_ALBEDO = 0.06
PAPER_ALBEDO = 0.85
# Standard pose set, one row per view: tilts about x and y and in-plane (degrees), then the board centre's
# offset from the convergence point along camera z, x and y (mm). Every view is tilted differently and the
# set spans 560-800 mm in depth and most of the image, so focal length, principal point and distortion are
# all observable and do not trade off against each other (near-axis, constant-depth views let a
# 0.03 px corner error move both focal lengths by 0.03 %, enough for a 0.13 mm depth bias).
_BASE_POSES = (
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (45.0, 0.0, 4.0, -60.0, -55.0, 20.0), (-45.0, 0.0, -4.0, 80.0, 75.0, -30.0),
    (0.0, 45.0, 6.0, -40.0, 45.0, 0.0), (0.0, -45.0, -6.0, 90.0, -85.0, 10.0), (35.0, 35.0, 12.0, -90.0, 0.0, 0.0),
    (-35.0, -35.0, -12.0, 110.0, 45.0, 45.0), (35.0, -35.0, 8.0, 20.0, 70.0, 50.0),
    (-35.0, 35.0, -8.0, 20.0, -70.0, -55.0), (20.0, 15.0, 10.0, -110.0, 10.0, -10.0),
    (-15.0, -20.0, -30.0, 120.0, -65.0, 50.0), (45.0, 15.0, 0.0, 40.0, 45.0, -65.0),
)
# Calibration exposure: white paper at the convergence distance near 70 % of full scale, because clipped
# whites shift the corners a sensor finds.
TARGET_EXPOSURE = 0.8
# A pose whose board faces the projector squarely, or sits close to it, would clip at that exposure (two of
# the ten standard views did: 2000-4000 saturated pixels); each view's exposure is lowered, like a camera's
# auto-exposure, until its brightest paper (99.9th percentile of the white frame) is at this fraction of
# full scale.
WHITE_LEVEL = 0.85


@dataclass(frozen=True)
class BoardPose:
    """Where the board is: X_camera = R @ X_board + t.

    Attributes
    ----------
    R : (3, 3) float64, board frame -> camera frame
    t : (3,) float64, mm, the board frame's origin in the camera frame
    """

    R: np.ndarray
    t: np.ndarray

    def to_dict(self) -> dict:
        return {"R": np.asarray(self.R).tolist(), "t_mm": np.asarray(self.t).tolist()}


def board_texture(board: BoardSpec, *, px_per_mm: float = TEXTURE_PX_PER_MM, margin_mm: float = MARGIN_MM
                  ) -> np.ndarray:
    """(h, w) float32 printed reflectance of the board (ink INK_ALBEDO, paper PAPER_ALBEDO)."""
    image = render_board(board, px_per_mm=px_per_mm, margin_mm=margin_mm).astype(np.float32) / 255.0
    return INK_ALBEDO + (PAPER_ALBEDO - INK_ALBEDO) * image


def board_mesh(board: BoardSpec, pose: BoardPose, *, margin_mm: float = MARGIN_MM) -> tuple[Surface, np.ndarray]:
    """The printed sheet as a two-triangle rectangle in the camera frame, with its texture coordinates.

    Returns
    -------
    surface : Surface
        4 vertices (mm, camera frame), 2 faces.
    uv : (4, 2) float32
        (0, 0) at the texture's top-left, u along its columns, v down its rows.
    """
    width, height = board.size_mm
    ox, oy = board_origin_mm(board, margin_mm=margin_mm)
    full_w, full_h = width + 2 * margin_mm, height + 2 * margin_mm
    # Sheet corners in the board frame: the texture's top-left edge sits at (-ox, -oy).
    corners = np.array([[-ox, -oy, 0.0], [full_w - ox, -oy, 0.0], [full_w - ox, full_h - oy, 0.0],
                        [-ox, full_h - oy, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], np.float32)
    vertices = corners @ np.asarray(pose.R).T + np.asarray(pose.t)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    surface = Surface(vertices, faces, np.full(4, PAPER_ALBEDO, np.float32),
                      meta={"frame": "camera", "units": "mm", "object": "calibration board"})
    return surface, uv


def _rotation(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    rx, ry, rz = (math.radians(a) for a in (rx_deg, ry_deg, rz_deg))
    Rx = cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0]
    Ry = cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0]
    Rz = cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0]
    return Ry @ Rx @ Rz


def target_poses(board: BoardSpec, n: int, *, distance_mm: float, lateral_mm: float = 0.0,
                 seed: int = 0) -> list:
    """`n` board poses spread over tilts and depths, each with the board's centre near the camera axis.

    Parameters
    ----------
    board : BoardSpec
    n : int
        Number of poses (1 .. 12 from a fixed, well-spread table; more repeat it with jitter).
    distance_mm : float
        Camera distance of the board's centre in the untilted pose (the rig's convergence distance).
    lateral_mm : float
        Shift of every board centre along camera x (toward the middle of the projector's field).
    seed : int
        Jitter of a degree and a few mm on every pose, so two target sets differ.

    Returns
    -------
    list[BoardPose]
    """
    if not 1 <= int(n) <= 60:
        raise FacescanError(f"the number of board poses must be 1-60, got {n}")
    rng = np.random.default_rng(int(seed))
    width, height = board.size_mm
    ox, oy = board_origin_mm(board, margin_mm=MARGIN_MM)
    centre_board = np.array([width / 2 + MARGIN_MM - ox, height / 2 + MARGIN_MM - oy, 0.0])
    poses = []
    for k in range(int(n)):
        rx, ry, rz, dz, dx, dy = _BASE_POSES[k % len(_BASE_POSES)]
        jitter = rng.normal(0.0, 1.0, 3)
        R = _rotation(rx + jitter[0], ry + jitter[1], rz + jitter[2])
        # Offsets scale with the distance, so a closer rig keeps the boards in view.
        scale = distance_mm / 680.0
        centre_camera = (np.array([lateral_mm + dx * scale, dy * scale, distance_mm + dz * scale])
                         + rng.normal(0.0, 5.0, 3) * [1, 1, 0])
        poses.append(BoardPose(R, centre_camera - R @ centre_board))
    return poses


def render_target(out_dir: str | Path, *, n_poses: int = 12, board: BoardSpec | str = DEFAULT_BOARD,
                  resolution=(640, 480), projector=(1024, 768), spp: int = 16, seed: int = 0, patterns=None,
                  camera=None, ambient: float = 0.03, rig=None, overwrite: bool = False, progress=None) -> Path:
    """Render the board in `n_poses` poses with the simulated rig and write the target folder.

    Parameters
    ----------
    out_dir : path
        Folder to create (refused if it exists and is not empty, unless `overwrite`).
    n_poses : int
        Board poses (>= 6 for a calibration that pins every parameter down; the 12 of the standard table
        give a face median error of 0.10 mm with the calibrated parameters, `benchmarks/bench_calibration.py`).
    board : BoardSpec or str
        The printed board (default a ChArUco 7x9, 30 mm squares, 18 mm 4x4 markers).
    resolution, projector : (int, int)
        Camera and projector (width, height), px (used when `rig` is None).
    spp : int
        Samples per camera pixel (board edges want 16 or more for unbiased corners).
    seed : int
        Render, pose-jitter and sensor-noise seed.
    patterns : PatternSpec, optional
        Default `facescan.acquisition.patterns.default_spec(*projector)` (Gray code + 4-step phase on both axes).
    camera : facescan.sim.camera_model.CameraModel, optional
        Default: the standard camera at exposure TARGET_EXPOSURE (no clipped whites).
    ambient : float
        Ambient light level (fraction of the projector's white).
    rig : facescan.sim.mitsuba_rig.SimulatedRig, optional
        A rig to reuse; its exact calibration is the truth written beside the captures.
    progress : callable, optional
        Called with (pose index, number of poses) after each pose.

    Returns
    -------
    Path of the target folder.
    """
    from facescan.acquisition.capture import replace_directory, write_capture
    from facescan.acquisition.patterns import default_spec
    from facescan.sim.camera_model import CameraModel
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig

    board = parse_board(board) if isinstance(board, str) else board
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise FacescanError(f"{out_dir} exists and is not empty: choose a new folder for the target, or overwrite it")
    if rig is None:
        rig = SimulatedRig(RigGeometry(camera_size=tuple(resolution), projector_size=tuple(projector)), spp=spp)
    spec = patterns or default_spec(*rig.geometry.projector_size)
    if tuple(spec.projector_size) != tuple(rig.geometry.projector_size):
        raise FacescanError(f"the pattern spec is for a {spec.projector_width}x{spec.projector_height} projector, the "
                            f"rig's is {rig.geometry.projector_size[0]}x{rig.geometry.projector_size[1]}")
    camera = camera or CameraModel(exposure=TARGET_EXPOSURE)
    geometry = rig.geometry
    # Centre the boards between the camera axis and the projector's, where both see them whole.
    poses = target_poses(board, n_poses, distance_mm=geometry.convergence_mm, lateral_mm=0.0, seed=seed)
    texture = board_texture(board)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        for k, pose in enumerate(poses):
            surface, uv = board_mesh(board, pose)
            rig.set_mesh(surface, texture=texture, uv=uv)
            view_camera = exposed_for_white(rig, camera, ambient=ambient, seed=seed * 1000 + k)
            frames = rig.capture(spec, camera=view_camera, ambient=ambient, seed=seed * 1000 + k)
            truth = rig.ground_truth()
            meta = {"source": "facescan.sim.calibration_target", "board": board.to_text(), "pose_index": k,
                    "pose": pose.to_dict(), "rig": rig.describe(), "camera_model": view_camera.to_dict(),
                    "ambient": float(ambient), "seed": int(seed)}
            write_capture(tmp / f"pose_{k:02d}", frames, spec,
                          ground_truth={"depth": truth.depth, "points": truth.points, "mask": truth.mask},
                          meta=meta, bit_depth=16)
            if progress is not None:
                progress(k + 1, len(poses))
        save_calibration(rig.calibration, tmp / TRUTH_FILE)
        doc = {"format": "facescan-calibration-target", "format_version": 1, "board": board.to_text(),
               "poses": [p.to_dict() for p in poses], "captures": [f"pose_{k:02d}" for k in range(len(poses))],
               "truth": TRUTH_FILE, "rig": rig.describe(), "seed": int(seed), "spp": int(rig.spp),
               "patterns": spec.to_dict()}
        (tmp / TARGET_JSON).write_text(json.dumps(doc, indent=1))
        replace_directory(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def exposed_for_white(rig, camera, *, ambient: float, seed: int, white_level: float = WHITE_LEVEL):
    """`camera` with its exposure lowered (never raised) so the board's white paper stays below `white_level`.

    Parameters
    ----------
    rig : facescan.sim.mitsuba_rig.SimulatedRig
        With the board already set as its mesh.
    camera : facescan.sim.camera_model.CameraModel
    ambient : float
        Ambient level the capture will use.
    seed : int
        Render seed (the ambient image is cached per seed, so the capture reuses it).
    white_level : float
        Fraction of full scale for the 99.9th percentile of the lit board under the white pattern.

    Returns
    -------
    CameraModel
    """
    from dataclasses import replace

    Wp, Hp = rig.geometry.projector_size
    white = rig.render(np.ones((Hp, Wp), np.float32), seed=seed, spp=4)[0]
    if ambient:
        white = white + np.float32(ambient) * rig.ambient_image(seed=seed)
    lit = white[white > 0]
    if lit.size == 0:
        return camera
    peak = float(np.percentile(lit, 99.9))
    if peak * camera.exposure <= white_level:
        return camera
    return replace(camera, exposure=white_level / peak)


def target_captures(target_dir: str | Path) -> tuple[list, Path, BoardSpec]:
    """(capture directories, truth file, board) of a folder written by `render_target`."""
    target_dir = Path(target_dir)
    index = target_dir / TARGET_JSON
    if not index.is_file():
        raise FacescanError(f"{target_dir} has no {TARGET_JSON}: not a calibration target from `facescan sim calib-target`")
    doc = json.loads(index.read_text())
    return [target_dir / c for c in doc["captures"]], target_dir / doc["truth"], parse_board(doc["board"])


def compare_calibrations(estimate, truth) -> dict:
    """How far a calibration is from the truth: focal lengths (%), principal points (px), baseline (mm), rotation (deg).

    Parameters
    ----------
    estimate, truth : RigCalibration

    Returns
    -------
    dict of absolute errors: camera_fx_pct, camera_fy_pct, projector_fx_pct, projector_fy_pct,
    camera_pp_px, projector_pp_px (Euclidean), baseline_mm (|baseline difference|),
    translation_mm (|T difference|), rotation_deg (angle of R_est R_true^T).
    """
    out = {}
    for name, a, b in (("camera", estimate.camera_matrix, truth.camera_matrix),
                       ("projector", estimate.projector_matrix, truth.projector_matrix)):
        out[f"{name}_fx_pct"] = float(100 * abs(a[0, 0] - b[0, 0]) / b[0, 0])
        out[f"{name}_fy_pct"] = float(100 * abs(a[1, 1] - b[1, 1]) / b[1, 1])
        out[f"{name}_pp_px"] = float(np.hypot(a[0, 2] - b[0, 2], a[1, 2] - b[1, 2]))
    out["baseline_mm"] = float(abs(estimate.baseline_mm - truth.baseline_mm))
    out["translation_mm"] = float(np.linalg.norm(estimate.T - truth.T))
    dR = estimate.R @ truth.R.T
    out["rotation_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return out
