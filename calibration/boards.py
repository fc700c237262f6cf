"""Calibration boards: their geometry as data, their detection in a camera image, their printed texture.

Two kinds of planar target are supported:

- ``chessboard:ROWSxCOLS:SQUARE_MM`` -- a plain chessboard; ROWS x COLS are its
  *inner* corners (OpenCV's pattern size), e.g. ``chessboard:9x7:75``. Both
  orders are tried when detecting, because tools disagree on which comes first.
- ``charuco:ROWSxCOLS:SQUARE_MM:MARKER_MM[:DICT]`` -- an opencv-contrib ChArUco
  board; ROWS x COLS are *squares* (as calib.io and OpenCV count them), DICT an
  ArUco dictionary name such as ``DICT_5X5_100`` (the default). Corners are
  identified by their markers, so partial views are fine.
- ``circles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM]`` -- a symmetric grid of dark
  circles, ROWS x COLS circles, centres SPACING_MM apart (diameter default half
  the spacing); found whole by ``cv2.findCirclesGrid``, both orders tried.
- ``acircles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM]`` -- OpenCV's asymmetric circle
  grid: ROWS rows of COLS circles, each row shifted by SPACING_MM against the
  previous and rows SPACING_MM apart (circle (i, j) at ((2 j + i % 2) s, i s),
  OpenCV's convention); no half-turn ambiguity.

Board frame: x along a row of corners, y down the columns, z = 0 on the
board, millimetres. Image points use OpenCV's convention (pixel centres at
integer coordinates).

A plain chessboard with an odd number of corners on both sides looks the
same after a half turn, so its corner order may come out rotated by 180
degrees from view to view. That is harmless for calibration (the pose absorbs
it); corner ids are therefore only stable within one view for such boards.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from facescan.errors import FacescanError

DEFAULT_DICTIONARY = "DICT_5X5_100"
BOARD_KINDS = ("chessboard", "charuco", "circles", "acircles")

# Termination of the classic detector's sub-pixel refinement: the corner moves
# by less than 1e-3 px, or 100 iterations.
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-3)
# Gaussian smoothing (px) before ChArUco corner refinement: sharp, aliased edges bias cornerSubPix
# by +-0.07 px per checker parity; 2 px brings it to +-0.01 px (see `_refine_charuco`).
CORNER_BLUR_PX = 2.0


class BoardNotFoundError(FacescanError):
    """The board is not (fully enough) visible in an image."""


@dataclass(frozen=True)
class BoardSpec:
    """Geometry of a planar calibration board.

    Attributes
    ----------
    kind : {'chessboard', 'charuco', 'circles', 'acircles'}
    rows, cols : int
        Chessboard: inner corners (OpenCV pattern size, both orders are tried).
        ChArUco: squares. Circle grids: circles (rows of `cols` circles).
    square_mm : float
        Side of one square, mm; circle grids: the spacing s (module docstring).
    marker_mm : float
        ChArUco marker side, mm (0 for a chessboard); circle grids: the circle
        diameter (0 = half the spacing).
    dictionary : str
        ChArUco ArUco dictionary name (cv2.aruco constant), e.g. 'DICT_5X5_100'.
    """

    kind: str
    rows: int
    cols: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = DEFAULT_DICTIONARY

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise FacescanError(f"board kind must be one of {', '.join(BOARD_KINDS)}, got {self.kind!r}")
        minimum = 3 if self.kind == "charuco" else 2
        if int(self.rows) < minimum or int(self.cols) < minimum:
            what = "inner corners" if self.kind == "chessboard" else "squares"
            raise FacescanError(f"a {self.kind} needs at least {minimum}x{minimum} {what}, got {self.rows}x{self.cols}")
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise FacescanError(f"board square size must be > 0 mm, got {self.square_mm}")
        if self.kind == "charuco":
            if not (0 < self.marker_mm < self.square_mm):
                raise FacescanError(f"ChArUco marker size must be between 0 and the square size "
                                    f"({self.square_mm} mm), got {self.marker_mm}")
            if not hasattr(cv2.aruco, self.dictionary):
                raise FacescanError(f"unknown ArUco dictionary {self.dictionary!r}: use a cv2.aruco name such as "
                                    f"{DEFAULT_DICTIONARY}")
        if self.is_circle_grid:
            if self.marker_mm == 0:
                object.__setattr__(self, "marker_mm", 0.5 * float(self.square_mm))
            nearest = self.square_mm * (np.sqrt(2.0) if self.kind == "acircles" else 1.0)
            if not (0 < self.marker_mm < nearest):
                raise FacescanError(f"circle diameter must be between 0 and the nearest centre distance "
                                    f"({nearest:g} mm), got {self.marker_mm}")
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "square_mm", float(self.square_mm))
        object.__setattr__(self, "marker_mm", float(self.marker_mm))

    @property
    def is_circle_grid(self) -> bool:
        return self.kind in ("circles", "acircles")

    @property
    def n_corners(self) -> int:
        """Number of corners (circle centres) a full view shows."""
        if self.kind == "chessboard" or self.is_circle_grid:
            return self.rows * self.cols
        return (self.rows - 1) * (self.cols - 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the checkered area, mm (chessboard: one square beyond the outer corners)."""
        if self.is_circle_grid:
            # One spacing of white beyond the outer centres on every side.
            across = 2 * (self.cols - 1) + (1 if self.rows > 1 else 0) if self.kind == "acircles" else self.cols - 1
            return ((across + 2) * self.square_mm, (self.rows + 1) * self.square_mm)
        if self.kind == "chessboard":
            # OpenCV's pattern size is (corners per row, corners per column); width follows the longer side
            # only by convention, so report (cols + 1, rows + 1) squares, the order `render_board` prints.
            return ((self.cols + 1) * self.square_mm, (self.rows + 1) * self.square_mm)
        return (self.cols * self.square_mm, self.rows * self.square_mm)

    def to_text(self) -> str:
        """The command-line form, `parse_board(spec.to_text()) == spec`."""
        if self.kind == "chessboard":
            return f"chessboard:{self.rows}x{self.cols}:{self.square_mm:g}"
        if self.is_circle_grid:
            return f"{self.kind}:{self.rows}x{self.cols}:{self.square_mm:g}:{self.marker_mm:g}"
        return f"charuco:{self.rows}x{self.cols}:{self.square_mm:g}:{self.marker_mm:g}:{self.dictionary}"

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        """The opencv-contrib board object (ChArUco only): `cols` squares across, `rows` down."""
        if self.kind != "charuco":
            raise FacescanError("only a ChArUco board has an aruco board object")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, dictionary)


@dataclass
class BoardDetection:
    """Board corners found in one image.

    Attributes
    ----------
    image_points : (n, 2) float64, px
        Sub-pixel corner positions, OpenCV pixel-centre convention.
    object_points : (n, 3) float64, mm, board frame (z = 0)
    ids : (n,) int64
        Corner identifiers: the ChArUco corner id, or the index in this view's
        chessboard grid (row-major over `grid`).
    grid : (int, int)
        (rows, cols) of the corner grid the ids index (detection order).
    image_size : (int, int)
        (width, height) of the image, px.
    """

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray
    grid: tuple[int, int]
    image_size: tuple[int, int]

    @property
    def n(self) -> int:
        return len(self.ids)

    def subset(self, keep: np.ndarray) -> "BoardDetection":
        """The detection restricted to corners where `keep` ((n,) bool) is True."""
        keep = np.asarray(keep, bool)
        return BoardDetection(self.image_points[keep], self.object_points[keep], self.ids[keep], self.grid,
                              self.image_size)


def parse_board(text: str) -> BoardSpec:
    """A `BoardSpec` from its command-line form.

    Parameters
    ----------
    text : str
        ``chessboard:ROWSxCOLS:SQUARE_MM`` (inner corners) or
        ``charuco:ROWSxCOLS:SQUARE_MM:MARKER_MM[:DICT]`` (squares).
    """
    s = str(text).strip()
    m = re.fullmatch(r"chessboard:(\d+)[xX](\d+):([0-9.]+)(?:mm)?", s)
    if m:
        return BoardSpec("chessboard", int(m.group(1)), int(m.group(2)), _number(m.group(3), s))
    m = re.fullmatch(r"(circles|acircles):(\d+)[xX](\d+):([0-9.]+)(?::([0-9.]+))?", s)
    if m:
        return BoardSpec(m.group(1), int(m.group(2)), int(m.group(3)), _number(m.group(4), s),
                         _number(m.group(5), s) if m.group(5) else 0.0)
    m = re.fullmatch(r"charuco:(\d+)[xX](\d+):([0-9.]+):([0-9.]+)(?::(DICT_[A-Z0-9_]+))?", s)
    if m:
        return BoardSpec("charuco", int(m.group(1)), int(m.group(2)), _number(m.group(3), s),
                         _number(m.group(4), s), m.group(5) or DEFAULT_DICTIONARY)
    raise FacescanError(f"cannot read the board {text!r}: use 'chessboard:ROWSxCOLS:SQUARE_MM' (inner corners, "
                        f"e.g. chessboard:9x7:75), 'charuco:ROWSxCOLS:SQUARE_MM:MARKER_MM[:DICT]' (squares, "
                        f"e.g. charuco:7x10:20:15:{DEFAULT_DICTIONARY}), or 'circles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM]' "
                        "/ 'acircles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM]' (circles, e.g. acircles:11x4:20)")


def _number(text: str, whole: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise FacescanError(f"board {whole!r}: {text!r} is not a number of millimetres") from None


def to_uint8(image: np.ndarray) -> np.ndarray:
    """An 8-bit view of a grayscale image for the detectors, stretched to its 0.5-99.5 percentile range.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise FacescanError(f"board detection needs a single-channel image, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image
    values = image.astype(np.float32)
    lo, hi = np.percentile(values[::4, ::4], [0.5, 99.5])
    if not hi > lo:
        raise BoardNotFoundError("the image is blank (no contrast), so no board can be seen in it")
    return np.clip((values - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def circle_grid_object_points(board: BoardSpec, pattern: tuple[int, int] | None = None) -> np.ndarray:
    """(n, 3) float64 mm: circle centres in OpenCV's order for pattern size (w per row, h rows), row-major."""
    w, h = pattern or (board.cols, board.rows)
    i, j = np.mgrid[0:h, 0:w].reshape(2, -1)
    x = (2 * j + i % 2) if board.kind == "acircles" else j
    return np.stack([x * board.square_mm, i * board.square_mm, np.zeros(len(i))], axis=1).astype(np.float64)


def chessboard_object_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """(w*h, 3) float64 mm: corner positions of an OpenCV pattern size (w per row, h rows), row-major."""
    w, h = pattern
    grid = np.mgrid[0:w, 0:h].T.reshape(-1, 2).astype(np.float64) * square_mm
    return np.hstack([grid, np.zeros((len(grid), 1))])


def detect_board(image: np.ndarray, board: BoardSpec, *, min_corners: int = 6) -> BoardDetection:
    """Find the board's corners in `image` with sub-pixel accuracy.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float
        Grayscale image of the board, ideally fully lit (the white frame).
    board : BoardSpec
    min_corners : int
        ChArUco: fewest corners accepted (a chessboard is found whole or not at all).

    Returns
    -------
    BoardDetection

    Raises
    ------
    BoardNotFoundError
        When the board is not in view, says what was looked for.
    """
    gray = to_uint8(image)
    size = (gray.shape[1], gray.shape[0])
    if board.kind == "chessboard":
        return _detect_chessboard(gray, board, size)
    if board.is_circle_grid:
        return _detect_circle_grid(gray, board, size)
    return _detect_charuco(gray, np.asarray(image), board, size, min_corners=min_corners)


def _detect_chessboard(gray: np.ndarray, board: BoardSpec, size: tuple[int, int]) -> BoardDetection:
    # The sector-based detector is more accurate than the classic one (0.35 vs 0.37 px camera RMS on the
    # procam photographs) and copes with blur and the projector's texture; the classic one plus cornerSubPix
    # is the fallback for images where it fails.
    orders = [(board.cols, board.rows)] + ([(board.rows, board.cols)] if board.rows != board.cols else [])
    for pattern in orders:
        found, corners = cv2.findChessboardCornersSB(
            gray, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not found:
            found, corners = cv2.findChessboardCorners(
                gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if found:
                corners = cv2.cornerSubPix(gray, corners, _subpix_window(corners, pattern), (-1, -1),
                                           _SUBPIX_CRITERIA)
        if found:
            points = corners.reshape(-1, 2).astype(np.float64)
            return BoardDetection(points, chessboard_object_points(pattern, board.square_mm),
                                  np.arange(len(points), dtype=np.int64), (pattern[1], pattern[0]), size)
    raise BoardNotFoundError(f"no {board.rows}x{board.cols} chessboard (inner corners, either order) found in the "
                             f"{size[0]}x{size[1]} image: check the board is fully in view, lit and in focus, "
                             "and that --board gives its inner-corner count")


def _detect_circle_grid(gray: np.ndarray, board: BoardSpec, size: tuple[int, int]) -> BoardDetection:
    symmetric = board.kind == "circles"
    flags = cv2.CALIB_CB_SYMMETRIC_GRID if symmetric else cv2.CALIB_CB_ASYMMETRIC_GRID
    orders = [(board.cols, board.rows)] + ([(board.rows, board.cols)] if symmetric and board.rows != board.cols else [])
    for pattern in orders:
        found, centres = cv2.findCirclesGrid(gray, pattern, flags=flags)
        if not found and symmetric:
            found, centres = cv2.findCirclesGrid(gray, pattern, flags=flags | cv2.CALIB_CB_CLUSTERING)
        if found:
            points = centres.reshape(-1, 2).astype(np.float64)
            if pattern != (board.cols, board.rows):
                rotated = BoardSpec(board.kind, board.cols, board.rows, board.square_mm, board.marker_mm)
                objects = circle_grid_object_points(rotated, pattern)
            else:
                objects = circle_grid_object_points(board, pattern)
            return BoardDetection(points, objects, np.arange(len(points), dtype=np.int64), (pattern[1], pattern[0]),
                                  size)
    what = "symmetric" if symmetric else "asymmetric"
    raise BoardNotFoundError(f"no {board.rows}x{board.cols} {what} circle grid found in the {size[0]}x{size[1]} "
                             "image: check the whole grid is in view, lit and in focus, and that --board gives its "
                             "rows of circles and circles per row")


def _subpix_window(corners: np.ndarray, pattern: tuple[int, int]) -> tuple[int, int]:
    """Half-size of the cornerSubPix window: a third of the smallest square seen, 3..15 px."""
    grid = corners.reshape(pattern[1], pattern[0], 2)
    step = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(), np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    half = int(np.clip(step / 3, 3, 15))
    return (half, half)


def _detect_charuco(gray: np.ndarray, image: np.ndarray, board: BoardSpec, size: tuple[int, int], *,
                    min_corners: int) -> BoardDetection:
    aruco_board = board.charuco_board()
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.CharucoDetector(aruco_board, cv2.aruco.CharucoParameters(), params)
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    n_found = 0 if ids is None else len(ids)
    if n_found < max(int(min_corners), 4):
        markers = 0 if marker_ids is None else len(marker_ids)
        raise BoardNotFoundError(f"ChArUco {board.to_text()}: {n_found} corners found ({markers} markers), need "
                                 f"{max(int(min_corners), 4)}: check the board and dictionary given with --board, "
                                 "and that the board is lit and in focus")
    ids = ids.reshape(-1).astype(np.int64)
    object_points = np.asarray(aruco_board.getChessboardCorners(), dtype=np.float64)[ids]
    points = _refine_charuco(image, corners.reshape(-1, 2).astype(np.float64), object_points, board)
    return BoardDetection(points, object_points, ids, (board.rows - 1, board.cols - 1), size)


def _refine_charuco(image: np.ndarray, points: np.ndarray, object_points: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Sharpen ChArUco corners with cornerSubPix on the full-precision image, flattened, cleared and smoothed.

    The detector refines on the 8-bit image with a fixed window that a marker
    can reach into on a tilted board (a marker's edge in the window pulls the
    corner). Here the image keeps its full bit depth and three biases are
    removed first (each measured against corners projected from the true pose
    on renders of the simulated rig):

    - uneven light: the board is lit more on one side (projector falloff, tilt),
      and a brightness slope across the window pulls the corner toward the
      brighter side; dividing by the paper's brightness (`flatten_illumination`)
      flattens it.
    - markers: they are painted over with paper white (mapped into the image by
      the board-to-image homography of the detected corners, grown by a pixel),
      so every corner sees a plain chessboard and its window can span 40 % of
      its own square, measured per corner.
    - sharp edges: on a focused, box-filtered image a square's edge is about one
      pixel wide, the finite-difference gradients alias, and corners of the two
      checker parities move by up to +-0.07 px in opposite directions (the same
      on an exact numpy render, so it is the estimator, not the renderer); a
      Gaussian of CORNER_BLUR_PX brings it to about +-0.01 px.
    """
    if len(points) < 4:
        return points
    d_obj = np.linalg.norm(object_points[:, None, :2] - object_points[None, :, :2], axis=2)
    d_img = np.linalg.norm(points[:, None] - points[None], axis=2)
    one_square = np.abs(d_obj - board.square_mm) < 1e-6 * board.square_mm
    if not one_square.any():
        return points
    px_per_square = float(np.median(d_img[one_square]))
    # Each corner's own square size: the shortest image distance to a neighbour one square away.
    local = np.where(one_square, d_img, np.inf).min(axis=1)
    local = np.where(np.isfinite(local), local, px_per_square)
    sigma = min(CORNER_BLUR_PX, 0.05 * px_per_square)
    halves = np.clip(np.floor(0.4 * local - sigma), 2, 15).astype(int)
    gray = flatten_illumination(np.asarray(image, dtype=np.float32), px_per_square)
    _paint_out_markers(gray, points, object_points, board)
    if sigma > 0.3:
        gray = cv2.GaussianBlur(gray, (0, 0), sigma)
    refined = points.copy()
    for half in np.unique(halves):
        rows = np.flatnonzero(halves == half)
        out = cv2.cornerSubPix(gray, points[rows].astype(np.float32).reshape(-1, 1, 2), (int(half), int(half)),
                               (-1, -1), _SUBPIX_CRITERIA)
        refined[rows] = out.reshape(-1, 2)
    return refined


def _paint_out_markers(flat: np.ndarray, points: np.ndarray, object_points: np.ndarray, board: BoardSpec) -> None:
    """Fill every marker of a flattened board image with paper white (1.0), in place.

    Markers are mapped by the homography of the detected corners (board plane
    to image, accurate to a pixel or so under moderate lens distortion) and grown
    by a pixel; the white margin around a marker (a fifth of a square on
    common boards) leaves room for that without touching the checkers.
    """
    H, _ = cv2.findHomography(object_points[:, :2], points, 0)
    if H is None:
        return
    outlines = np.asarray(board.charuco_board().getObjPoints(), np.float64)[:, :, :2]   # (m, 4, 2) mm
    mapped = cv2.perspectiveTransform(outlines.reshape(-1, 1, 2), H).reshape(-1, 4, 2)
    mask = np.zeros(flat.shape, np.uint8)
    shift = 4  # sub-pixel vertices for fillPoly
    cv2.fillPoly(mask, list(np.rint(mapped * (1 << shift)).astype(np.int32)), 1, lineType=cv2.LINE_8, shift=shift)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    flat[mask.astype(bool)] = 1.0


def flatten_illumination(image: np.ndarray, px_per_square: float) -> np.ndarray:
    """(H, W) float32 image divided by its paper brightness (1 on lit white paper).

    Parameters
    ----------
    image : (H, W) float32, linear intensity
    px_per_square : float
        Board square side in the image, px. A grey closing (max then min) with
        a window larger than a square fills the black squares and markers with
        the surrounding paper's level and leaves a smooth slope of light as it
        is; a light blur of the result evens out its blocky steps.
    """
    size = int(2 * round(0.75 * px_per_square) + 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    paper = cv2.morphologyEx(image, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_REPLICATE)
    paper = cv2.GaussianBlur(paper, (0, 0), max(px_per_square / 4.0, 1.0))
    floor = max(float(np.percentile(paper, 99)) * 1e-3, 1e-12)
    return image / np.maximum(paper, floor)


def render_board(board: BoardSpec, *, px_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
    """The board's printed face as an image, for texturing a simulated target.

    Parameters
    ----------
    board : BoardSpec
    px_per_mm : float
        Texture resolution.
    margin_mm : float
        White border around the checkered area.

    Returns
    -------
    image : (H, W) uint8
        255 white, 0 black; pixel (0, 0) is the board's top-left (x right, y down
        in the board frame). The first inner corner (board origin) sits one square
        plus the margin from the top-left edge.
    """
    if px_per_mm <= 0:
        raise FacescanError(f"px_per_mm must be > 0, got {px_per_mm}")
    width_mm, height_mm = board.size_mm
    margin_px = int(round(margin_mm * px_per_mm))
    w, h = int(round(width_mm * px_per_mm)), int(round(height_mm * px_per_mm))
    if board.kind == "charuco":
        inner = board.charuco_board().generateImage((w, h), marginSize=0, borderBits=1)
    elif board.is_circle_grid:
        inner = _render_circles(board, w, h, px_per_mm)
    else:
        # Squares alternate with the top-left one black, as printed boards usually are.
        yy, xx = np.mgrid[0:h, 0:w]
        sq = board.square_mm * px_per_mm
        inner = np.where(((xx + 0.5) // sq + (yy + 0.5) // sq) % 2 == 0, 0, 255).astype(np.uint8)
    return cv2.copyMakeBorder(inner, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)


def _render_circles(board: BoardSpec, w: int, h: int, px_per_mm: float) -> np.ndarray:
    """Dark circles on white, their edges anti-aliased over one texel (a crisp edge biases the detected centre)."""
    yy, xx = (np.mgrid[0:h, 0:w] + 0.5) / px_per_mm
    distance = np.full((h, w), np.inf)
    radius = 0.5 * board.marker_mm
    for x, y, _ in circle_grid_object_points(board) + np.array([board.square_mm, board.square_mm, 0.0]):
        # Only the box around each circle can be inside it.
        x0, x1 = int(max((x - radius - 1) * px_per_mm, 0)), int(min((x + radius + 1) * px_per_mm + 1, w))
        y0, y1 = int(max((y - radius - 1) * px_per_mm, 0)), int(min((y + radius + 1) * px_per_mm + 1, h))
        d = np.hypot(xx[y0:y1, x0:x1] - x, yy[y0:y1, x0:x1] - y)
        np.minimum(distance[y0:y1, x0:x1], d, out=distance[y0:y1, x0:x1])
    return np.clip(((distance - radius) * px_per_mm + 0.5) * 255.0, 0, 255).astype(np.uint8)


def board_origin_mm(board: BoardSpec, *, margin_mm: float = 0.0) -> tuple[float, float]:
    """Where the board frame's origin sits in `render_board`'s image: (x, y) mm from its top-left edge.

    A chessboard's origin is its first inner corner (one square in), a circle
    grid's its first circle's centre (one spacing in); OpenCV's ChArUco frame
    starts at the outer corner of the checkered area.
    """
    inset = board.square_mm if board.kind == "chessboard" or board.is_circle_grid else 0.0
    return (inset + margin_mm, inset + margin_mm)


def neighbour_pairs(detection: BoardDetection, square_mm: float) -> np.ndarray:
    """(m, 2) int indices into the detection of corner pairs one square apart (for spacing checks)."""
    p = detection.object_points[:, :2]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    i, j = np.nonzero(np.triu(np.abs(d - square_mm) < 1e-6 * square_mm, 1))
    return np.stack([i, j], axis=1)
