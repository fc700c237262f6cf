"""A fast virtual range scanner: a face mesh in, a `RangeGrid` with realistic defects out.

It stands in for the coded-light rig when building large databases: one
frontal pinhole camera, a z-buffer rasterizer (numba) and an exact ray-plane
intersection per pixel, so a 640 x 480 scan takes about 70 ms of CPU instead
of a Mitsuba render per pattern. The output is the same data type the
coded-light path gives (`facescan.geometry.surface.RangeGrid`, then
`RangeGrid.to_surface()`).

Geometry
--------
Camera frame: OpenCV (x right, y down, z forward), pinhole, principal point
at the image centre, pixel centres at integer coordinates. The default camera
is 640 x 480 with ``fx = fy = 700 px``; the head is placed so the mean face's
nose tip is 600 mm in front of the camera, which samples the face at about
0.86 mm per pixel at the nose tip and 0.9-1.0 mm on the cheeks (the model's
own edges are ~3 mm, so finer sampling would only interpolate flat
triangles), about 45-50 k valid pixels on the head and neck: plenty for a
2500-point canonical form, cheap for preprocessing. ``ScannerConfig.with_resolution``
keeps the field of view and scales the focal length with the width.

The head's model frame (+y up, +z out of the face) maps to the camera by
``diag(1, -1, -1)`` (the face looks at the camera, the subject's left is the
image's right), then a small random head pose: rotation about a pivot in the
neck (yaw, pitch, roll ~ N(0, 3, 2, 2 deg), clipped at 2.5 sigma) and a
translation ~ N(0, 3 mm) per axis. ``X_cam = R @ X_model + t``; the pose is in
``RangeGrid.meta['pose']`` and `Pose.apply` maps any model point (e.g.
ground-truth landmarks) into the scan frame.

Defect model (all on by default; ``defects=False`` gives the ideal z-buffer)
-----------------------------------------------------------------------------
- Depth noise: Gaussian, sigma ``depth_noise_mm = 0.2`` mm, along the
  viewing ray (a structured-light depth error moves a point along its ray).
- Grazing angles: pixels whose surface normal makes more than
  ``grazing_deg = 72`` degrees with the viewing ray return nothing (too
  little light comes back, the code is smeared over too many pixels).
- Mouth cavity: pixels that see the mouth socket, gums, tongue or teeth (the
  model's regions) return nothing; with the mouth open this is a hole inside
  the lips, as real scanners show (dark, wet, interreflecting).
- Eyes: the eyeballs are specular: pixels on them whose normal is within
  ``specular_deg = 25`` degrees of the ray (the highlight and the cornea) are
  dropped, and the rest of the eyeball is kept with probability
  ``eyeball_keep = 0.5`` (speckled partial loss).
- Spikes: ``Poisson(spike_rate = 8)`` single-pixel outliers per scan, moved
  along their ray by +-U(2, 3.5) pixel footprints (1.7-3 mm at the default
  0.86 mm/pixel, 9-15 sigma of the noise): decoding errors that stay
  connected in the mesh, because `RangeGrid.to_surface` cuts only edges
  longer than 4 median edges (a larger single-pixel jump would just vanish).
- Outlier blobs: ``Poisson(blob_rate = 1)`` clusters of radius U(1, 2.5)
  pixels per scan, moved towards the camera by U(5, 20) mm
  (interreflections, hair): they become small islands floating off the face.
- Holes: ``Poisson(hole_rate = 1.5)`` small round holes per scan, radius
  U(1, 3.5) pixels, at random valid pixels (dust, saturation, occlusion of
  the projector).
- Silhouettes: pixels at depth jumps are left as measured; `to_surface`
  drops the long edges that bridge them.

Texture
-------
``texture = clip(exposure * albedo * (ambient + (1 - ambient) * max(0, n.l))
+ N(0, texture_noise))`` with the albedo and the normal interpolated
(smooth vertex normals) at the hit point, a per-scan light direction within
30 degrees of the camera axis, ``ambient ~ U(0.15, 0.3)`` and
``exposure ~ U(0.8, 1.15)``. The albedo is what `facescan.sim.albedo` gives.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numba
import numpy as np

from facescan.errors import FacescanError
from facescan.geometry.measures import vertex_normals
from facescan.geometry.surface import RangeGrid

# The neck pivot of the head pose, model frame, mm (below and behind the mouth).
HEAD_PIVOT_MODEL = np.array([0.0, -60.0, 0.0])
# The mean face's nose tip, model frame, mm: placed at `distance_mm` on the optical axis.
NOSE_TIP_MODEL = np.array([0.0, 4.1, 130.7])
MODEL_TO_CAMERA = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class ScannerConfig:
    """Camera, placement and defect model of the virtual scanner (see module docstring)."""

    width: int = 640
    height: int = 480
    focal_px: float = 700.0
    distance_mm: float = 600.0
    yaw_sigma_deg: float = 3.0
    pitch_sigma_deg: float = 2.0
    roll_sigma_deg: float = 2.0
    shift_sigma_mm: float = 3.0
    depth_noise_mm: float = 0.2
    grazing_deg: float = 72.0
    specular_deg: float = 25.0
    eyeball_keep: float = 0.5
    spike_rate: float = 8.0
    spike_footprints: tuple = (2.0, 3.5)
    blob_rate: float = 1.0
    blob_radius_px: tuple = (1.0, 2.5)
    blob_shift_mm: tuple = (5.0, 20.0)
    hole_rate: float = 1.5
    hole_radius_px: tuple = (1.0, 3.5)
    light_cone_deg: float = 30.0
    ambient: tuple = (0.15, 0.3)
    exposure: tuple = (0.8, 1.15)
    texture_noise: float = 0.01

    def __post_init__(self):
        if int(self.width) < 16 or int(self.height) < 16:
            raise FacescanError(f"scanner resolution {self.width}x{self.height} is too small; give at least 16x16")
        if not self.focal_px > 0 or not self.distance_mm > 0:
            raise FacescanError("scanner focal length and distance must be positive")

    def with_resolution(self, width: int, height: int) -> "ScannerConfig":
        """The same field of view at another resolution (focal length scales with the width)."""
        return replace(self, width=int(width), height=int(height), focal_px=self.focal_px * width / self.width)

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K (OpenCV)."""
        return np.array([[self.focal_px, 0.0, (self.width - 1) / 2.0],
                         [0.0, self.focal_px, (self.height - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Pose:
    """A rigid head pose: ``X_cam = R @ X_model + t`` (mm)."""

    R: np.ndarray
    t: np.ndarray
    angles_deg: tuple = (0.0, 0.0, 0.0)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Model-frame points (..., 3) mm -> camera frame (..., 3) float64 mm."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def to_dict(self) -> dict:
        yaw, pitch, roll = self.angles_deg
        return {"yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll, "R": self.R.tolist(), "t_mm": self.t.tolist(),
                "convention": "X_cam = R @ X_model + t; model +y up +z out of face; camera OpenCV"}


def _rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Head rotation in the model frame: yaw about +y, pitch about +x, roll about +z."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def make_pose(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0,
              shift_mm=(0.0, 0.0, 0.0), *, config: ScannerConfig = ScannerConfig()) -> Pose:
    """The pose that turns the head by the given angles about the neck pivot and shifts it (camera frame, mm)."""
    head = _rotation(yaw_deg, pitch_deg, roll_deg)
    R = MODEL_TO_CAMERA @ head
    # The nose tip of the unrotated head lands on the optical axis at distance_mm.
    nose_cam = MODEL_TO_CAMERA @ NOSE_TIP_MODEL
    t0 = np.array([0.0, 0.0, config.distance_mm]) - nose_cam
    # Rotation about the pivot: X' = H (X - p) + p, then the fixed placement.
    t = MODEL_TO_CAMERA @ (HEAD_PIVOT_MODEL - head @ HEAD_PIVOT_MODEL) + t0 + np.asarray(shift_mm, dtype=np.float64)
    return Pose(R=R, t=t, angles_deg=(float(yaw_deg), float(pitch_deg), float(roll_deg)))


def random_pose(rng: np.random.Generator, *, config: ScannerConfig = ScannerConfig()) -> Pose:
    """A small random head pose (sigmas from `config`, angles clipped at 2.5 sigma)."""
    sigmas = np.array([config.yaw_sigma_deg, config.pitch_sigma_deg, config.roll_sigma_deg])
    angles = np.clip(rng.standard_normal(3), -2.5, 2.5) * sigmas
    shift = rng.standard_normal(3) * config.shift_sigma_mm
    return make_pose(*angles, shift, config=config)


@numba.njit(cache=True, nogil=True)
def _rasterize(u, v, z, faces, width, height):
    """Z-buffer: the nearest triangle index per pixel (-1: none). u, v pixels, z mm (per vertex)."""
    depth = np.full((height, width), np.inf)
    index = np.full((height, width), -1, dtype=np.int32)
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        if z[i0] <= 0.0 or z[i1] <= 0.0 or z[i2] <= 0.0:
            continue
        u0, v0, u1, v1, u2, v2 = u[i0], v[i0], u[i1], v[i1], u[i2], v[i2]
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        if area == 0.0:
            continue
        cmin = max(int(np.ceil(min(u0, u1, u2))), 0)
        cmax = min(int(np.floor(max(u0, u1, u2))), width - 1)
        rmin = max(int(np.ceil(min(v0, v1, v2))), 0)
        rmax = min(int(np.floor(max(v0, v1, v2))), height - 1)
        iz0, iz1, iz2 = 1.0 / z[i0], 1.0 / z[i1], 1.0 / z[i2]
        for r in range(rmin, rmax + 1):
            for c in range(cmin, cmax + 1):
                w0 = ((u1 - c) * (v2 - r) - (u2 - c) * (v1 - r)) / area
                w1 = ((u2 - c) * (v0 - r) - (u0 - c) * (v2 - r)) / area
                w2 = 1.0 - w0 - w1
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                # 1/z is affine in screen space: perspective-correct depth.
                zz = 1.0 / (w0 * iz0 + w1 * iz1 + w2 * iz2)
                if zz < depth[r, c]:
                    depth[r, c] = zz
                    index[r, c] = f
    return index


def pixel_rays(config: ScannerConfig) -> np.ndarray:
    """Unnormalised viewing rays (H, W, 3) float64 with z = 1, camera frame."""
    K = config.intrinsics
    cols, rows = np.meshgrid(np.arange(config.width), np.arange(config.height))
    return np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(cols.shape)], axis=2)


@dataclass
class _Hits:
    """What the ideal z-buffer sees: per hit pixel (flat index) the triangle, 3-D point and barycentrics."""

    pixel: np.ndarray      # (k,) int64 flat pixel index
    face: np.ndarray       # (k,) int64 triangle index
    point: np.ndarray      # (k, 3) mm camera frame
    bary: np.ndarray       # (k, 3) barycentric weights of the face's corners
    ray: np.ndarray        # (k, 3) unit viewing ray
    cos_incidence: np.ndarray  # (k,) |cos| of the angle between face normal and ray


def _cast(points: np.ndarray, faces: np.ndarray, config: ScannerConfig) -> _Hits:
    """Rasterize, then intersect each pixel's ray exactly with the plane of its triangle."""
    K = config.intrinsics
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points[:, 0] / z + K[0, 2]
        v = K[1, 1] * points[:, 1] / z + K[1, 2]
    index = _rasterize(u, v, z, faces, config.width, config.height).ravel()
    pixel = np.flatnonzero(index >= 0)
    face = index[pixel].astype(np.int64)
    ray = pixel_rays(config).reshape(-1, 3)[pixel]
    a, b, c = (points[faces[face, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    denom = np.einsum("ij,ij->i", normal, ray)
    denom = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    t = np.einsum("ij,ij->i", normal, a) / denom
    point = ray * t[:, None]
    # Barycentrics of the hit inside its triangle (sub-areas along the normal).
    n2 = np.einsum("ij,ij->i", normal, normal)
    w_a = np.einsum("ij,ij->i", np.cross(c - b, point - b), normal) / n2
    w_b = np.einsum("ij,ij->i", np.cross(a - c, point - c), normal) / n2
    bary = np.clip(np.stack([w_a, w_b, 1.0 - w_a - w_b], 1), 0.0, 1.0)
    bary /= bary.sum(1, keepdims=True)
    unit_ray = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    cos_inc = np.abs(np.einsum("ij,ij->i", normal, unit_ray)) / np.sqrt(n2)
    return _Hits(pixel, face, point, bary, unit_ray, cos_inc)


def _random_light(rng: np.random.Generator, cone_deg: float) -> np.ndarray:
    """Unit direction towards the light (camera frame), within `cone_deg` of the direction to the camera."""
    theta = np.radians(cone_deg) * np.sqrt(rng.uniform())
    phi = rng.uniform(0.0, 2.0 * np.pi)
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)])


def _random_disks(valid: np.ndarray, count: int, radius_px: tuple, rng: np.random.Generator) -> list:
    """`count` disks (H, W) bool centred on random valid pixels, radii U(*radius_px) pixels."""
    candidates = np.flatnonzero(valid)
    if count == 0 or candidates.size == 0:
        return []
    rows, cols = np.divmod(rng.choice(candidates, size=count), valid.shape[1])
    radii = rng.uniform(*radius_px, size=count)
    rr, cc = np.ogrid[: valid.shape[0], : valid.shape[1]]
    # A handful of disks, each vectorized over the image.
    return [(rr - r) ** 2 + (cc - c) ** 2 <= rad ** 2 for r, c, rad in zip(rows, cols, radii)]


def scan_face(vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray, *, rng: np.random.Generator,
              config: ScannerConfig = ScannerConfig(), pose: Pose | None = None,
              no_return: np.ndarray | None = None, specular: np.ndarray | None = None,
              defects: bool = True) -> RangeGrid:
    """Scan a face mesh given in the model frame.

    Parameters
    ----------
    vertices : (V, 3) float, mm, model frame (+y up, +z out of the face)
    faces : (T, 3) int, counter-clockwise seen from outside
    albedo : (V,) float in [0, 1], per-vertex grayscale reflectance
    rng : numpy Generator
        Source of the pose (if not given), light, exposure and every defect.
    config : ScannerConfig
    pose : Pose, optional
        Head pose; drawn with `random_pose` when None.
    no_return : (V,) bool, optional
        Vertices whose triangles return no data (the mouth cavity).
    specular : (V,) bool, optional
        Vertices of specular surfaces (the eyeballs), partly lost.
    defects : bool
        False gives the ideal z-buffer: no noise, holes, spikes or dropped
        pixels (light and exposure still drawn, so the texture is comparable).

    Returns
    -------
    RangeGrid
        points (H, W, 3) mm camera frame, valid, texture (H, W) float32; meta
        holds the camera, pose, light, exposure and defect counts.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    albedo = np.asarray(albedo, dtype=np.float64).reshape(-1)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise FacescanError(f"scan_face needs finite (V, 3) vertices in mm, got shape {vertices.shape}")
    if len(albedo) != len(vertices):
        raise FacescanError(f"scan_face got {len(albedo)} albedo values for {len(vertices)} vertices")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise FacescanError("scan_face needs (T, 3) faces indexing the given vertices")
    if pose is None:
        pose = random_pose(rng, config=config)
    points = pose.apply(vertices)
    hits = _cast(points, faces, config)
    H, W = config.height, config.width

    light = _random_light(rng, config.light_cone_deg)
    ambient = rng.uniform(*config.ambient)
    exposure = rng.uniform(*config.exposure)
    corners = faces[hits.face]
    normal = np.einsum("ij,ijk->ik", hits.bary, vertex_normals(points, faces)[corners])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    lambert = np.clip(normal @ light, 0.0, None)
    shade = exposure * np.einsum("ij,ij->i", hits.bary, albedo[corners]) * (ambient + (1 - ambient) * lambert)

    keep = np.ones(len(hits.pixel), dtype=bool)
    depth_noise = np.zeros(len(hits.pixel))
    counts = {"grazing": 0, "cavity": 0, "specular": 0, "spikes": 0, "blobs": 0, "holes": 0}
    if defects:
        grazing = hits.cos_incidence < np.cos(np.radians(config.grazing_deg))
        cavity = np.zeros_like(keep) if no_return is None else np.asarray(no_return, bool)[corners].any(1)
        eye = np.zeros_like(keep) if specular is None else np.asarray(specular, bool)[corners].any(1)
        eye_lost = eye & ((hits.cos_incidence > np.cos(np.radians(config.specular_deg)))
                          | (rng.uniform(size=len(keep)) > config.eyeball_keep))
        keep &= ~(grazing | cavity | eye_lost)
        counts.update(grazing=int(grazing.sum()), cavity=int((cavity & ~grazing).sum()),
                      specular=int((eye_lost & ~cavity & ~grazing).sum()))
        image_keep = np.zeros(H * W, dtype=bool)
        image_keep[hits.pixel[keep]] = True
        holes = _random_disks(image_keep.reshape(H, W), int(rng.poisson(config.hole_rate)), config.hole_radius_px, rng)
        for hole in holes:
            keep &= ~hole.ravel()[hits.pixel]
        depth_noise = rng.normal(0.0, config.depth_noise_mm, size=len(keep))
        kept = np.flatnonzero(keep)
        n_spikes = min(int(rng.poisson(config.spike_rate)), kept.size)
        spikes = rng.choice(kept, size=n_spikes, replace=False)
        footprint = hits.point[spikes, 2] / config.focal_px  # mm per pixel at the spike's depth
        depth_noise[spikes] += rng.choice([-1.0, 1.0], size=n_spikes) * rng.uniform(
            *config.spike_footprints, size=n_spikes) * footprint
        # Blobs: clusters of kept pixels pulled towards the camera (after the spikes, so they may cover one).
        image_keep[:] = False
        image_keep[hits.pixel[keep]] = True
        blobs = _random_disks(image_keep.reshape(H, W), int(rng.poisson(config.blob_rate)), config.blob_radius_px, rng)
        for blob in blobs:
            in_blob = blob.ravel()[hits.pixel] & keep
            depth_noise[in_blob] = -rng.uniform(*config.blob_shift_mm)
        counts.update(spikes=n_spikes, blobs=len(blobs), holes=len(holes))
        shade = shade + rng.normal(0.0, config.texture_noise, size=len(shade))

    grid_points = np.full((H * W, 3), np.nan)
    grid_points[hits.pixel[keep]] = hits.point[keep] + depth_noise[keep, None] * hits.ray[keep]
    valid = np.zeros(H * W, dtype=bool)
    valid[hits.pixel[keep]] = True
    texture = np.zeros(H * W, dtype=np.float32)
    texture[hits.pixel] = np.clip(shade, 0.0, 1.0)
    grid_points = grid_points.reshape(H, W, 3)
    valid = valid.reshape(H, W)
    meta = {
        "source": "facescan.sim.range_scanner",
        "frame": "camera",
        "camera": {"width": W, "height": H, "K": config.intrinsics.tolist()},
        "pose": pose.to_dict(),
        "light_direction": light.tolist(),
        "ambient": float(ambient),
        "exposure": float(exposure),
        "defects": defects,
        "defect_counts": counts,
        "pixels_on_object": int(len(hits.pixel)),
    }
    return RangeGrid(points=grid_points, valid=valid, texture=texture.reshape(H, W), meta=meta)
