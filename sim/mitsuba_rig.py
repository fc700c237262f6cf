"""The simulated coded-light rig: a camera, a projector and a subject mesh in a real Mitsuba 3 scene.

The world frame of the scene *is* the camera frame in OpenCV axes (x right,
y down, z forward, mm). The camera sits at the origin looking down +z; the
projector sits `baseline_mm` to its right and is aimed at the point
(0, 0, `convergence_mm`) on the camera axis. `RigGeometry.calibration()` gives
the exact `RigCalibration` of that arrangement, and the conventions below are
what make it exact (each is checked by a test that renders a known point):

- Mitsuba's ``look_at`` builds local axes (left, up, forward); an OpenCV
  rotation is therefore ``M[:3, :3] @ diag(-1, -1, 1)``.
- ``fov`` is the full angle along ``fov_axis``; pixels are square, so
  ``f = size / (2 tan(fov / 2))`` along that axis.
- Mitsuba pixel ``i`` covers [i, i + 1) with its centre at i + 0.5, OpenCV puts
  that centre at i: ``cx = W / 2 - 0.5``. The projector follows the same rule
  for its texels (a half-texel slip here is a depth bias of almost a mm).
- The projector bitmap is not flipped: row 0 is the top, column 0 the left,
  as seen from the projector looking out.

Rendering is linear in the projected image and the camera is monochrome, so
three patterns travel in one render as the R, G and B channels of the
projector bitmap (the subject's albedo is gray, the same in every channel).
Gray-code and phase patterns are constant along one axis, so the projector
takes them as a texture two texels thin across it (`SimulatedRig._projector_dict`),
and with one sample per pixel and direct light, each pixel's radiance is a
fixed factor times one texture lookup, so after one render per layout and
mesh every frame is a lookup (`SimulatedRig._shading_of`). Both give the
frames of the full render to within 1e-4 of white (tested); at spp 1 the
default 38-pattern set costs 2 renders, otherwise 13 to 16. The sampler puts each pixel's
samples on a fixed regular sub-pixel grid, so every frame integrates the same
pixel area around the pixel centre, as a real pixel does; noise that differs
from frame to frame is the camera model's job (`facescan.sim.camera_model`).

The projector bitmap has 2x2 texels per projector pixel, blurred by the lens
(0.5 px) and looked up bilinearly: crisp nearest-neighbour texels would make
the projected sinusoids staircases and bias phase decoding by up to half a
projector pixel. Ground truth is a ray cast through each pixel centre on the
same mesh (exact), with projector visibility by a shadow ray.

Radiance units: the projector's scale is set so that a white projector pixel
on a white (albedo 1) Lambertian surface facing it at the convergence point
(0, 0, `convergence_mm`) gives radiance 1.0; an ambient level ``a`` gives radiance ``a * albedo`` on an
unoccluded surface.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from facescan.geometry.surface import Surface
from facescan.calibration.model import RigCalibration
from facescan.errors import FacescanError

PREFERRED_VARIANT = "llvm_ad_rgb"
FALLBACK_VARIANT = "scalar_rgb"
# Debian's libllvm19; the machine's default LLVM 15 crashes drjit 1.x kernels.
LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
                   "/usr/lib/llvm-19/lib/libLLVM.so.1", "/usr/lib/llvm-19/lib/libLLVM-19.so")
# Skin rendered "glossy": the albedo under a rough dielectric sheen (skin's oily outer layer).
SKIN_SPECULAR = 0.5
SKIN_ROUGHNESS = 0.35
# Camera rays for the ground truth start this far before the camera centre is irrelevant; shadow
# rays toward the projector stop this fraction short of it.
SHADOW_RAY_SLACK = 1e-4

_MITSUBA = {}


def _ambient_emitter() -> dict:
    """The uniform environment of radiance 1 that the ambient frame is rendered under (a fresh dict per scene)."""
    return {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}


def load_mitsuba(variant: str | None = None):
    """Import Mitsuba 3 with a vectorized variant, falling back to ``scalar_rgb`` with a warning.

    Parameters
    ----------
    variant : str, optional
        Force a variant ('llvm_ad_rgb' or 'scalar_rgb'). By default the LLVM
        variant is tried first; `DRJIT_LIBLLVM_PATH` is pinned to Debian's
        libllvm19 when that library exists and the variable is unset.

    Returns
    -------
    module
        The `mitsuba` module with the variant set.
    """
    wanted = variant or PREFERRED_VARIANT
    if wanted in _MITSUBA:
        mi = _MITSUBA[wanted]
        if mi.variant() != wanted:
            mi.set_variant(wanted)
        return mi
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        for candidate in LLVM_CANDIDATES:
            if Path(candidate).exists():
                os.environ["DRJIT_LIBLLVM_PATH"] = candidate
                break
    try:
        import mitsuba as mi
    except ImportError as error:
        raise FacescanError(f"the simulated rig needs Mitsuba 3 ({error}); install it with `pip install mitsuba`") from None
    try:
        mi.set_variant(wanted)
    except (ImportError, AttributeError, RuntimeError) as error:
        if variant is not None:
            raise FacescanError(f"Mitsuba variant {variant!r} is not available here ({error})") from None
        warnings.warn(f"Mitsuba variant {wanted} is unavailable ({error}); rendering with {FALLBACK_VARIANT}, "
                      "about 3x slower (install Debian's libllvm19 or set DRJIT_LIBLLVM_PATH)", RuntimeWarning,
                      stacklevel=2)
        wanted = FALLBACK_VARIANT
        mi.set_variant(wanted)
    _MITSUBA[wanted] = mi
    return mi


VALID_SPP = (1, 4, 16, 64, 256)


def _check_spp(spp) -> int:
    """`spp` as an int if Mitsuba's stratified sampler can lay it on a regular grid, else raise."""
    if isinstance(spp, bool) or int(spp) != spp or int(spp) not in VALID_SPP:
        raise FacescanError(f"spp must be one of {', '.join(map(str, VALID_SPP))} (a square grid of sub-pixel "
                            f"samples, a power of two per side), got {spp!r}")
    return int(spp)


def opencv_rotation(mi_transform) -> np.ndarray:
    """(3, 3) float64 rotation, OpenCV local axes -> world, of a Mitsuba ``look_at`` transform."""
    M = np.array(mi_transform.matrix, dtype=np.float64).reshape(4, 4)
    return M[:3, :3] @ np.diag([-1.0, -1.0, 1.0])


def pinhole_matrix(width: int, height: int, fov_deg: float, fov_axis: str) -> np.ndarray:
    """(3, 3) float64 OpenCV intrinsics of a Mitsuba pinhole of `fov_deg` along `fov_axis` ('x' or 'y')."""
    along = width if fov_axis == "x" else height
    f = along / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RigGeometry:
    """Where the camera and the projector are and what they see.

    Attributes
    ----------
    camera_size : (int, int)
        (width, height), px.
    camera_fov_deg : float
        Full vertical field of view, degrees (vertical so the face fits at any aspect).
    projector_size : (int, int)
        (width, height), px.
    projector_fov_deg : float
        Full horizontal field of view of the projector, degrees.
    baseline_mm : float
        Projector centre at (baseline_mm, 0, 0) in the camera frame (to the camera's right).
    convergence_mm : float
        Both optical axes pass through (0, 0, convergence_mm).
    """

    camera_size: tuple = (640, 480)
    camera_fov_deg: float = 28.0
    projector_size: tuple = (1024, 768)
    projector_fov_deg: float = 36.0
    baseline_mm: float = 200.0
    convergence_mm: float = 680.0

    def __post_init__(self):
        for name in ("camera_size", "projector_size"):
            size = tuple(int(v) for v in getattr(self, name))
            if len(size) != 2 or min(size) < 8 or max(size) > 8192:
                raise FacescanError(f"rig {name} must be (width, height) between 8 and 8192 px, got {getattr(self, name)}")
            object.__setattr__(self, name, size)
        for name in ("camera_fov_deg", "projector_fov_deg"):
            if not 1.0 <= float(getattr(self, name)) <= 120.0:
                raise FacescanError(f"rig {name} must be between 1 and 120 degrees, got {getattr(self, name)}")
        if not 10.0 <= self.baseline_mm <= 2000.0:
            raise FacescanError(f"rig baseline must be 10-2000 mm, got {self.baseline_mm}")
        if not 100.0 <= self.convergence_mm <= 10000.0:
            raise FacescanError(f"rig convergence distance must be 100-10000 mm, got {self.convergence_mm}")

    @property
    def projector_center(self) -> np.ndarray:
        """(3,) float64, mm, camera frame."""
        return np.array([self.baseline_mm, 0.0, 0.0])

    @property
    def target(self) -> np.ndarray:
        """(3,) float64, mm: the point both optical axes pass through."""
        return np.array([0.0, 0.0, self.convergence_mm])

    def camera_matrix(self) -> np.ndarray:
        return pinhole_matrix(*self.camera_size, self.camera_fov_deg, "y")

    def projector_matrix(self) -> np.ndarray:
        return pinhole_matrix(*self.projector_size, self.projector_fov_deg, "x")

    def projector_rotation(self) -> np.ndarray:
        """(3, 3) float64: projector OpenCV axes -> camera frame (columns: right, down, forward)."""
        forward = self.target - self.projector_center
        forward /= np.linalg.norm(forward)
        down = np.array([0.0, 1.0, 0.0])
        right = np.cross(down, forward)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward], axis=1)

    def calibration(self) -> RigCalibration:
        """The exact calibration of this rig (no distortion; X_proj = R X_cam + T)."""
        R_world_proj = self.projector_rotation()
        R = R_world_proj.T
        T = -R @ self.projector_center
        return RigCalibration(
            camera_matrix=self.camera_matrix(), camera_dist=np.zeros(5), camera_size=self.camera_size,
            projector_matrix=self.projector_matrix(), projector_dist=np.zeros(5), projector_size=self.projector_size,
            R=R, T=T, meta={"source": "facescan.sim.mitsuba_rig exact", "baseline_mm": float(self.baseline_mm),
                            "convergence_mm": float(self.convergence_mm)},
        )

    def with_camera_size(self, width: int, height: int) -> "RigGeometry":
        return replace(self, camera_size=(int(width), int(height)))


@dataclass
class GroundTruth:
    """What each camera pixel really sees, by a ray cast through its centre on the rendered mesh.

    Attributes
    ----------
    depth : (H, W) float32, mm along camera z; NaN where `mask` is False
    points : (H, W, 3) float32, mm, camera frame; NaN where `mask` is False
    mask : (H, W) bool, the pixel centre's ray hits the mesh
    lit : (H, W) bool, the hit point is inside the projector's image, faces camera and
        projector from the same side and has an unoccluded line to the projector centre
    label : (H, W) int16, the hit triangle's label (see `SimulatedRig.set_mesh`), -1 where none
    normals : (H, W, 3) float32, unit geometric normal facing the camera; NaN where `mask` is False
    """

    depth: np.ndarray
    points: np.ndarray
    mask: np.ndarray
    lit: np.ndarray
    label: np.ndarray
    normals: np.ndarray
    label_names: tuple = ()

    def save(self, path: str | Path) -> Path:
        """Write ground_truth.npz (depth, points, mask as the capture contract says; lit, label extra)."""
        path = Path(path)
        np.savez_compressed(path, depth=self.depth, points=self.points, mask=self.mask, lit=self.lit,
                            label=self.label, label_names=np.array(self.label_names, dtype=str))
        return path


class SimulatedRig:
    """A Mitsuba scene of the rig, loaded once; render any projector image on any mesh.

    Parameters
    ----------
    geometry : RigGeometry, optional
        Camera, projector and their placement (default: a face scanner at 0.6-0.7 m).
    spp : {1, 4, 16, 64, 256}
        Samples per camera pixel, on a regular sub-pixel grid (Mitsuba's
        stratified sampler without jitter) under a box filter: their mean is the
        pixel centre, so the rendered pixel integrates its area without shifting
        its centroid (1 = the ray through the centre, what the ground truth casts).
    skin : {'diffuse', 'glossy'}
        Lambertian albedo, or the albedo with a rough dielectric sheen (Disney principled).
    max_depth : int
        Mitsuba path depth: 2 is direct light only, 3 adds one interreflection.
    projector_supersample : int
        The projector bitmap given to Mitsuba has this many texels per projector
        pixel per axis (filled by `facescan.sim.camera_model.ProjectorResponse`, looked up
        bilinearly); 1 means crisp pixels with nearest filtering.
    projector_blur_px : float
        Projector lens blur (Gaussian sigma, projector px). The default 0.5 px with
        2x supersampling removes the staircase of crisp pixels, which would otherwise
        bias each phase-decoded point by up to half a projector pixel (~0.7 mm here).
    projector_black_level, projector_gamma : float
        Projector response (see `facescan.sim.camera_model.ProjectorResponse`).
    variant : str, optional
        Mitsuba variant (default llvm_ad_rgb, falling back to scalar_rgb).

    Attributes
    ----------
    calibration : RigCalibration
        The exact calibration of the rig.
    """

    def __init__(self, geometry: RigGeometry | None = None, *, spp: int = 4, skin: str = "diffuse",
                 max_depth: int = 2, projector_supersample: int = 2, projector_blur_px: float = 0.5,
                 projector_black_level: float = 0.0, projector_gamma: float = 1.0, variant: str | None = None):
        from facescan.sim.camera_model import ProjectorResponse

        self.geometry = geometry or RigGeometry()
        _check_spp(spp)
        if skin not in ("diffuse", "glossy"):
            raise FacescanError(f"skin must be 'diffuse' or 'glossy', got {skin!r}")
        if int(max_depth) < 2:
            raise FacescanError(f"max_depth must be >= 2 (2 = direct light only), got {max_depth}")
        self.spp = int(spp)
        self.skin = skin
        self.max_depth = int(max_depth)
        self.projector_response = ProjectorResponse(black_level=projector_black_level, gamma=projector_gamma,
                                                    blur_px=projector_blur_px, supersample=projector_supersample)
        self.calibration = self.geometry.calibration()
        self._mi = load_mitsuba(variant)
        self._variant = self._mi.variant()
        self._scene = None
        self._scenes = {}  # 'main' / 'full' -> (scene, parameters) of the current mesh (see `_light`)
        self._lit_by = None  # the emitter of the main scene that has sampling weight 1 now
        self._integrators = {}
        self._shading = {}
        self._labels = None
        self._label_names = ()

    # ------------------------------------------------------------------ scene
    @property
    def variant(self) -> str:
        return self._variant

    def _use_variant(self):
        """Mitsuba's variant is process-global: switch back if other code changed it since."""
        if self._mi.variant() != self._variant:
            self._mi.set_variant(self._variant)
        return self._mi

    @property
    def vectorized(self) -> bool:
        return not self.variant.startswith("scalar")

    def _bitmap_shape(self) -> tuple:
        s = self.projector_response.supersample
        Wp, Hp = self.geometry.projector_size
        return (Hp * s, Wp * s, 3)

    def _sensor_dict(self, spp: int) -> dict:
        mi = self._mi
        W, H = self.geometry.camera_size
        return {
            "type": "perspective", "fov": float(self.geometry.camera_fov_deg), "fov_axis": "y",
            "near_clip": 1.0, "far_clip": 1e5,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, -1, 0]),
            "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"},
                     "pixel_format": "rgb", "sample_border": False},
            "sampler": {"type": "stratified", "sample_count": int(spp), "jitter": False},
        }

    def _bsdf_dict(self, albedo_texture: dict) -> dict:
        if self.skin == "diffuse":
            inner = {"type": "diffuse", "reflectance": albedo_texture}
        else:
            # Disney principled: the albedo under a dielectric sheen (specular 0.5 = IOR 1.5, F0 4 %).
            inner = {"type": "principled", "base_color": albedo_texture, "roughness": SKIN_ROUGHNESS,
                     "specular": SKIN_SPECULAR, "metallic": 0.0}
        # Two-sided: an open mesh seen from behind (a neck cut, the mouth socket) is still a surface.
        return {"type": "twosided", "bsdf": inner}

    def _make_mesh(self, surface: Surface, texture: np.ndarray | None, uv: np.ndarray | None):
        mi = self._mi
        V, F = surface.vertices, surface.faces
        has_uv = texture is not None
        mesh = mi.Mesh("subject", len(V), len(F), has_vertex_normals=True, has_vertex_texcoords=has_uv)
        params = mi.traverse(mesh)

        def fill(key, values, dtype):
            # The buffer's own type (a JIT array, or a dynamic array in scalar variants).
            params[key] = type(params[key])(np.ascontiguousarray(values, dtype=dtype).ravel())

        fill("vertex_positions", V, np.float32)
        fill("faces", F, np.uint32)
        if has_uv:
            fill("vertex_texcoords", uv, np.float32)
        params.update()
        if not has_uv:
            albedo = np.full(len(V), 0.5, np.float32) if surface.albedo is None else surface.albedo
            mesh.add_attribute("vertex_albedo", 3, np.repeat(np.clip(albedo, 0, 1).astype(np.float32), 3).tolist())
        mesh.recompute_vertex_normals()
        return mesh

    def _albedo_texture(self, texture: np.ndarray | None) -> dict:
        if texture is None:
            return {"type": "mesh_attribute", "name": "vertex_albedo"}
        image = np.repeat(np.clip(texture, 0, 1).astype(np.float32)[..., None], 3, axis=2)
        return {"type": "bitmap", "data": self._mi.TensorXf(image), "raw": True, "filter_type": "bilinear",
                "wrap_mode": "clamp"}

    def set_mesh(self, mesh: Surface, *, labels: np.ndarray | None = None, label_names=(),
                 texture: np.ndarray | None = None, uv: np.ndarray | None = None) -> None:
        """Put a mesh (camera frame, mm) in front of the rig; the scene is rebuilt once per mesh.

        Parameters
        ----------
        mesh : Surface
            Vertices (n, 3) mm in the camera frame, faces (m, 3); `mesh.albedo`
            (n,) in [0, 1] is the per-vertex reflectance (0.5 if None).
        labels : (m,) int, optional
            A label per triangle (e.g. the face model's region), reported per pixel
            in the ground truth; `label_names` names them.
        texture : (h, w) float, optional
            A printed texture (e.g. a calibration board) in [0, 1] used instead
            of the per-vertex albedo, looked up through `uv`.
        uv : (n, 2) float, optional
            Texture coordinates per vertex in [0, 1]: (0, 0) is the top-left
            corner of texture row 0, column 0; u runs along the columns and v
            down the rows (checked by a test).
        """
        if not isinstance(mesh, Surface):
            raise FacescanError(f"set_mesh takes a Surface (vertices, faces, albedo), got {type(mesh).__name__}")
        if mesh.n_faces == 0:
            raise FacescanError("the mesh has no triangles: nothing to render")
        if not np.isfinite(mesh.vertices).all():
            raise FacescanError("the mesh has non-finite vertex coordinates")
        if (texture is None) != (uv is None):
            raise FacescanError("a printed texture needs per-vertex uv coordinates and vice versa")
        if texture is not None:
            texture = np.asarray(texture, dtype=np.float32)
            uv = np.asarray(uv, dtype=np.float32)
            if texture.ndim != 2 or uv.shape != (mesh.n_vertices, 2):
                raise FacescanError(f"texture must be (h, w) and uv (n, 2); got {texture.shape} and {uv.shape}")
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int16).reshape(-1)
            if labels.shape != (mesh.n_faces,):
                raise FacescanError(f"labels must give one value per triangle ({mesh.n_faces}), got {labels.shape}")
        z = mesh.vertices[:, 2]
        if z.max() <= 0:
            raise FacescanError("the mesh is behind the camera (all z <= 0 mm in the camera frame): "
                                "place it in front (facescan.sim.mitsuba_rig.subject_surface places a face)")
        mi = self._use_variant()
        subject = self._make_mesh(mesh, texture, uv)
        bsdf = mi.load_dict(self._bsdf_dict(self._albedo_texture(texture)))
        subject.set_bsdf(bsdf)
        self._subject = subject
        self._scenes = {}
        self._shading = {}  # layout -> texture lookups of the lit pixels (see `_shading_of`)
        self._scene = self._main_scene()[0]  # the ray casts of the ground truth use it too
        self._bsdf = bsdf
        self._labels = labels
        self._label_names = tuple(label_names)
        self._vertices64 = mesh.vertices.astype(np.float32).astype(np.float64)
        self._faces = mesh.faces

    # Projector textures. Gray-code and phase patterns are constant along one axis, so for them the projector
    # takes a texture two texels thin across that axis ("columns": (2, w, 3) for patterns that vary along
    # the columns, "rows": (h, 2, 3)); bilinear lookups between two equal texels return the same values as
    # the full (h, w, 3) bitmap does, without building, uploading and reading 38 MB per render (measured:
    # ~105 -> ~70 CPU-ms per render at 640x480, spp 1, 2048x1536 texels).
    TEXTURE_LAYOUTS = ("full", "columns", "rows")

    def _texture_shape(self, layout: str) -> tuple:
        h, w, c = self._bitmap_shape()
        return {"full": (h, w, c), "columns": (2, w, c), "rows": (h, 2, c)}[layout]

    def _projector_dict(self, layout: str) -> dict:
        """The projector emitter whose texture has `layout` ('full', 'columns' or 'rows').

        Mitsuba's projector fixes the aspect ratio of its image plane from its
        texture's resolution when it is built (mitsuba3 src/emitters/projector.cpp:
        ``perspective_projection(size, size, ...)``), so a thin texture would
        squeeze the picture into a sliver. Stretching the projector's local y axis
        by ``(w_tex / h_tex) / (w / h)`` restores the true field of view: a point
        maps to the same (u, v) on the thin texture as on the full one. The scale
        leaves the local z and the optical axis unchanged, so the 1 / z^2
        irradiance fall-off is the same too (checked by a test against the full texture).
        """
        mi = self._mi
        g = self.geometry
        h, w, _ = self._bitmap_shape()
        th, tw, _ = self._texture_shape(layout)
        stretch = (tw / th) / (w / h)
        to_world = mi.ScalarTransform4f().look_at(origin=g.projector_center.tolist(), target=g.target.tolist(),
                                                  up=[0, -1, 0])
        if stretch != 1.0:
            to_world = to_world @ mi.ScalarTransform4f().scale([1.0, stretch, 1.0])
        filter_type = "nearest" if self.projector_response.supersample == 1 else "bilinear"
        return {
            "type": "projector", "fov": float(g.projector_fov_deg), "fov_axis": "x",
            # Irradiance falls as 1 / distance^2 (mm): full white gives radiance 1 on albedo 1 at the target.
            "scale": float(np.sum((g.target - g.projector_center) ** 2)),
            "to_world": to_world,
            "irradiance": {"type": "bitmap", "data": mi.TensorXf(np.zeros((th, tw, 3), np.float32)), "raw": True,
                           "filter_type": filter_type, "wrap_mode": "clamp"},
        }

    def _ambient_in_main_scene(self) -> bool:
        # Direct light only, without BSDF sampling: a projector render never looks up the environment, so the
        # environment can sit in the same scene with sampling weight 0. A path tracer would see it.
        return self.max_depth == 2

    def _main_scene(self):
        """(scene, parameters): the mesh with the 'columns' and 'rows' projectors (and the ambient environment).

        One scene per mesh: building one costs ~0.15 CPU-s, nearly all of it the
        acceleration structure of the mesh, so the lights share it and `_light`
        switches between them by their sampling weights (a weight of 0 is never
        sampled; weight 1 alone gives the same image as a scene with that light alone).
        """
        if "main" not in self._scenes:
            mi = self._use_variant()
            emitters = {f"projector_{layout}": self._projector_dict(layout) for layout in ("columns", "rows")}
            if self._ambient_in_main_scene():
                emitters["ambient"] = _ambient_emitter()
            scene = mi.load_dict({"type": "scene", "sensor": self._sensor_dict(self.spp), **emitters,
                                  "subject": self._subject})
            self._scenes["main"] = (scene, mi.traverse(scene))
            self._lit_by = None
        return self._scenes["main"]

    def _light(self, light: str):
        """(scene, parameters, emitter name) rendering with `light` alone: a layout, or 'ambient'."""
        mi = self._use_variant()
        if light == "full" or (light == "ambient" and not self._ambient_in_main_scene()):
            if light not in self._scenes:
                emitter = (self._projector_dict("full") if light == "full" else
                           _ambient_emitter())
                scene = mi.load_dict({"type": "scene", "sensor": self._sensor_dict(self.spp), light: emitter,
                                      "subject": self._subject})
                self._scenes[light] = (scene, mi.traverse(scene))
            return (*self._scenes[light], light)
        scene, params = self._main_scene()
        name = light if light == "ambient" else f"projector_{light}"
        if self._lit_by != name:
            for key in [k for k in params.keys() if k.endswith(".sampling_weight") and not k.startswith("subject.")]:
                params[key] = 1.0 if key == f"{name}.sampling_weight" else 0.0
            params.update()
            self._lit_by = name
        return scene, params, name

    def _integrator(self, light: str):
        """The integrator of a projector render or of the ambient render (emitters never seen directly)."""
        kind = "ambient" if light == "ambient" else "projector"
        if kind not in self._integrators:
            if kind == "ambient":
                spec = {"type": "direct", "hide_emitters": True}
            elif self.max_depth == 2:
                spec = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0, "hide_emitters": True}
            else:
                spec = {"type": "path", "max_depth": self.max_depth, "hide_emitters": True}
            self._integrators[kind] = self._use_variant().load_dict(spec)
        return self._integrators[kind]

    def _require_mesh(self):
        if self._scene is None:
            raise FacescanError("no mesh in the rig yet: call set_mesh(surface) first")

    # ------------------------------------------------------------------ rendering
    def _check_images(self, images) -> np.ndarray:
        images = np.asarray(images, dtype=np.float32)
        if images.ndim == 2:
            images = images[None]
        Wp, Hp = self.geometry.projector_size
        if images.ndim != 3 or images.shape[1:] != (Hp, Wp):
            raise FacescanError(f"projector images must be (Hp, Wp) = ({Hp}, {Wp}) or a stack (K, {Hp}, {Wp}), "
                                f"got shape {images.shape}: the patterns were made for another projector")
        if not np.isfinite(images).all():
            raise FacescanError("projector images hold NaN or infinite values")
        return images

    def render_triplet(self, bitmap: np.ndarray, *, seed: int = 0, spp: int | None = None,
                       layout: str = "full") -> np.ndarray:
        """Render one projector texture already through the projector response; (H, W, 3) float32 radiance.

        `bitmap` is (h, w, 3) for ``layout='full'``, or the thin texture of
        ``'columns'`` (2, w, 3) / ``'rows'`` (h, 2, 3) (see `_projector_dict`).
        """
        mi = self._use_variant()
        scene, params, name = self._light(layout)
        params[f"{name}.irradiance.data"] = mi.TensorXf(np.ascontiguousarray(bitmap, dtype=np.float32))
        params.update()
        image = mi.render(scene, integrator=self._integrator(layout), seed=int(seed), spp=_check_spp(spp or self.spp))
        return np.array(image, dtype=np.float32)

    @staticmethod
    def _layout_of(emitted: np.ndarray) -> str:
        """'columns' or 'rows' for an emitted image that is a broadcast 1-D profile (see `ProjectorResponse.emit`), else 'full'."""
        if emitted.strides[0] == 0:
            return "columns"
        if emitted.strides[1] == 0:
            return "rows"
        return "full"

    def _render_chunk(self, emitted: list, *, seed: int, spp: int | None) -> np.ndarray:
        """(len(emitted), H, W) radiance of up to three emitted images, rendered as the channels of one texture per layout.

        Images of one layout share a render; a chunk mixing column and row
        patterns takes one render per layout; any 2-D image sends the whole
        chunk through the full texture.
        """
        layouts = [self._layout_of(e) for e in emitted]
        groups = {"full": list(range(len(emitted)))} if "full" in layouts else \
            {layout: [c for c, l in enumerate(layouts) if l == layout] for layout in dict.fromkeys(layouts)}
        W, H = self.geometry.camera_size
        out = np.empty((len(emitted), H, W), np.float32)
        for layout, channels in groups.items():
            if layout != "full" and self._shades_by_lookup(spp):
                for c in channels:
                    out[c] = self._shade(layout, emitted[c])
                continue
            shape = self._texture_shape(layout)
            bitmap = np.zeros(shape, np.float32)
            for c in channels:
                bitmap[..., c] = emitted[c][:shape[0], :shape[1]]
            rendered = self.render_triplet(bitmap, seed=seed, spp=spp, layout=layout)
            out[channels] = np.moveaxis(rendered[..., channels], -1, 0)
        return out

    # Deferred shading. With one sample per pixel (through its centre) and direct light only, a pixel's
    # radiance is (its BSDF, cosine, 1 / z^2 and shadow factor) x (the projector texture at the one (u, v)
    # its surface point maps to), both fixed by the mesh. So one Mitsuba render per thin layout, of a texture
    # holding the texel coordinate in one channel and 1 in another, gives both per pixel, and every pattern
    # of that layout is then a bilinear lookup of its 1-D profile: ~2 ms per frame instead of a ~70 ms
    # render of three, the same radiance to float rounding (checked by a test against real renders).
    def _shades_by_lookup(self, spp: int | None) -> bool:
        return _check_spp(spp or self.spp) == 1 and self.max_depth == 2

    def _shading_of(self, layout: str) -> tuple:
        """(pixels, weight, i0, i1, f) of `layout` on the current mesh, rendered once per mesh.

        pixels : (m,) int64 flat indices of the pixels the projector lights; weight : (m,) float32 their
        radiance per unit texture value; i0, i1 : (m,) int64 the texels either side of the pixel's lookup
        and f : (m,) float32 the bilinear weight of i1, as Mitsuba's clamped bilinear lookup takes them.
        """
        if layout not in self._shading:
            th, tw, _ = self._texture_shape(layout)
            n = tw if layout == "columns" else th
            ramp = np.arange(n, dtype=np.float32)  # texel i holds i: bilinear lookups return the texel position
            bitmap = np.zeros((th, tw, 3), np.float32)
            bitmap[..., 0] = ramp[None, :] if layout == "columns" else ramp[:, None]
            bitmap[..., 1] = 1.0
            rendered = self.render_triplet(bitmap, spp=1, layout=layout).reshape(-1, 3)
            weight = rendered[:, 1]
            pixels = np.flatnonzero(weight > 0)
            weight = weight[pixels]
            position = np.clip(rendered[pixels, 0] / weight, 0.0, n - 1)
            i0 = np.floor(position).astype(np.int64)
            self._shading[layout] = (pixels, weight, i0, np.minimum(i0 + 1, n - 1), (position - i0).astype(np.float32))
        return self._shading[layout]

    def _shade(self, layout: str, emitted: np.ndarray) -> np.ndarray:
        """(H, W) float32 radiance of one emitted thin-layout image, by lookup (see `_shading_of`)."""
        pixels, weight, i0, i1, f = self._shading_of(layout)
        profile = emitted[0] if layout == "columns" else emitted[:, 0]
        W, H = self.geometry.camera_size
        out = np.zeros(H * W, np.float32)
        a = profile[i0]
        out[pixels] = weight * (a + f * (profile[i1] - a))
        return out.reshape(H, W)

    def render(self, images: np.ndarray, *, seed: int = 0, spp: int | None = None, progress=None) -> np.ndarray:
        """Render projector images on the current mesh.

        Parameters
        ----------
        images : (Hp, Wp) or (K, Hp, Wp) float, the ideal projector images in [0, 1]
            (row 0 top, column 0 left as seen from the projector).
        seed : int
            Sampler seed, used for every render of the call (see the module docstring).
        spp : int, optional
            Samples per pixel (default: the rig's).
        progress : callable, optional
            Called with the number of images done after each render.

        Returns
        -------
        (K, H, W) float32
            Linear radiance per camera pixel (1.0 = white on albedo 1 facing the projector at the convergence point).
        """
        self._require_mesh()
        images = self._check_images(images)
        W, H = self.geometry.camera_size
        out = np.empty((len(images), H, W), np.float32)
        response = self.projector_response
        for start in range(0, len(images), 3):
            chunk = images[start:start + 3]
            out[start:start + len(chunk)] = self._render_chunk([response.emit(image) for image in chunk],
                                                               seed=seed, spp=spp)
            if progress is not None:
                progress(start + len(chunk))
        return out

    def render_pattern(self, image: np.ndarray, *, seed: int = 0, spp: int | None = None) -> np.ndarray:
        """Render a single projector image (Hp, Wp); (H, W) float32 linear radiance."""
        return self.render(image, seed=seed, spp=spp)[0]

    def render_frames(self, mesh: Surface | None, patterns, *, seed: int = 0, spp: int | None = None,
                      progress=None) -> np.ndarray:
        """(K, H, W) float32 radiance of every pattern of `patterns` (a PatternSpec or a (K, Hp, Wp) stack) on `mesh`.

        `mesh` None renders on the mesh already set.
        """
        if mesh is not None:
            self.set_mesh(mesh)
        if hasattr(patterns, "to_dict"):
            from facescan.acquisition.patterns import generate_patterns
            Wp, Hp = self.geometry.projector_size
            spec_size = tuple(int(v) for v in patterns.projector_size)
            if spec_size != (Wp, Hp):
                raise FacescanError(f"the pattern spec is for a {spec_size[0]}x{spec_size[1]} projector but the rig's "
                                    f"projector is {Wp}x{Hp}")
            patterns = generate_patterns(patterns)
        return self.render(patterns, seed=seed, spp=spp, progress=progress)

    def render_ambient(self, *, seed: int = 0, spp: int | None = None) -> np.ndarray:
        """(H, W) float32 radiance of the mesh under a uniform environment of radiance 1 (no projector light)."""
        self._require_mesh()
        mi = self._use_variant()
        scene, _, _ = self._light("ambient")
        image = mi.render(scene, integrator=self._integrator("ambient"), seed=int(seed),
                          spp=_check_spp(spp or self.spp))
        return np.array(image, dtype=np.float32)[..., 0]

    # ------------------------------------------------------------------ ground truth
    def camera_rays(self) -> np.ndarray:
        """(H, W, 3) float64 unit directions of the rays through every pixel centre, camera frame."""
        W, H = self.geometry.camera_size
        K = self.calibration.camera_matrix
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def ground_truth(self) -> GroundTruth:
        """Exact per-pixel depth, points, mask and projector visibility, by ray casting the rendered mesh."""
        self._require_mesh()
        self._use_variant()
        W, H = self.geometry.camera_size
        d = self.camera_rays().reshape(-1, 3)
        if self.vectorized:
            t, n, prim = self._cast_vectorized(d)
        else:
            t, n, prim = self._cast_scalar(d)
        hit = np.isfinite(t)
        points = d * t[:, None]
        # Geometric normals toward the camera (the mesh may be wound either way).
        flip = np.einsum("ij,ij->i", n, d) > 0
        n[flip] *= -1
        lit = hit & self._lit(points, n, hit)
        label = np.full(H * W, -1, np.int16)
        if self._labels is not None:
            label[hit] = self._labels[prim[hit]]
        nan = np.float32(np.nan)
        points32 = np.where(hit[:, None], points, nan).astype(np.float32)
        normals32 = np.where(hit[:, None], n, nan).astype(np.float32)
        return GroundTruth(depth=points32[:, 2].reshape(H, W).copy(), points=points32.reshape(H, W, 3),
                           mask=hit.reshape(H, W), lit=lit.reshape(H, W), label=label.reshape(H, W),
                           normals=normals32.reshape(H, W, 3), label_names=self._label_names)

    def _cast_vectorized(self, d: np.ndarray):
        mi = self._mi
        ray = mi.Ray3f(o=mi.Point3f(0.0, 0.0, 0.0), d=mi.Vector3f(*(d[:, i].astype(np.float32) for i in range(3))))
        si = self._scene.ray_intersect(ray)
        valid = np.array(si.is_valid(), dtype=bool)
        t = np.where(valid, np.array(si.t, dtype=np.float64), np.inf)
        n = np.stack([np.array(si.n[i], dtype=np.float64) for i in range(3)], axis=1)
        prim = np.array(si.prim_index, dtype=np.int64)
        t[~valid] = np.nan
        return self._refine_t(t, d, prim, valid), n, prim

    def _cast_scalar(self, d: np.ndarray):
        # Fallback variant only: one ray per call (slow, but exact and off the hot path).
        mi = self._mi
        t = np.full(len(d), np.nan)
        n = np.zeros((len(d), 3))
        prim = np.zeros(len(d), np.int64)
        for i, di in enumerate(d):
            si = self._scene.ray_intersect(mi.Ray3f(mi.Point3f(0, 0, 0), mi.Vector3f(*di)))
            if si.is_valid():
                t[i], n[i], prim[i] = si.t, np.array(si.n), si.prim_index
        valid = np.isfinite(t)
        return self._refine_t(t, d, prim, valid), n, prim

    def _refine_t(self, t, d, prim, valid):
        """Re-intersect hit triangles in float64 (Mitsuba's float32 t carries ~0.02 mm at 700 mm)."""
        V = np.asarray(self._vertices64)
        F = self._faces
        tri = V[F[prim[valid]]]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        normal = np.cross(e1, e2)
        dv = d[valid]
        denom = np.einsum("ij,ij->i", dv, normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t64 = np.einsum("ij,ij->i", tri[:, 0], normal) / denom
        good = np.isfinite(t64) & (np.abs(t64 - t[valid]) < 0.5)
        out = t.copy()
        idx = np.flatnonzero(valid)
        out[idx[good]] = t64[good]
        return out

    def _lit(self, points: np.ndarray, normals: np.ndarray, hit: np.ndarray) -> np.ndarray:
        calib = self.calibration
        Xp = points @ calib.R.T + calib.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = Xp[:, :2] / Xp[:, 2:3] * np.diag(calib.projector_matrix)[:2] + calib.projector_matrix[:2, 2]
        Wp, Hp = calib.projector_size
        inside = hit & (Xp[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < Wp - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < Hp - 0.5)
        to_proj = self.geometry.projector_center - points
        facing = np.einsum("ij,ij->i", np.nan_to_num(normals), to_proj) > 0  # normals already face the camera
        candidates = np.flatnonzero(inside & facing)
        lit = np.zeros(len(points), bool)
        if candidates.size == 0:
            return lit
        unoccluded = self._unoccluded(points[candidates], normals[candidates])
        lit[candidates[unoccluded]] = True
        return lit

    def _unoccluded(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        mi = self._mi
        target = self.geometry.projector_center
        # Start a hair off the surface (toward the camera side) so the ray does not hit its own triangle.
        origin = points + normals * 1e-2
        direction = target - origin
        dist = np.linalg.norm(direction, axis=1)
        direction /= dist[:, None]
        if self.vectorized:
            ray = mi.Ray3f(o=mi.Point3f(*(origin[:, i].astype(np.float32) for i in range(3))),
                           d=mi.Vector3f(*(direction[:, i].astype(np.float32) for i in range(3))))
            ray.maxt = mi.Float((dist * (1 - SHADOW_RAY_SLACK)).astype(np.float32))
            return ~np.array(self._scene.ray_test(ray), dtype=bool)
        out = np.zeros(len(points), bool)
        for i in range(len(points)):
            ray = mi.Ray3f(mi.Point3f(*origin[i]), mi.Vector3f(*direction[i]))
            ray.maxt = float(dist[i] * (1 - SHADOW_RAY_SLACK))
            out[i] = not self._scene.ray_test(ray)
        return out


    # ------------------------------------------------------------------ camera frames
    def ambient_image(self, *, seed: int = 0) -> np.ndarray:
        """(H, W) float32 ambient radiance at level 1 for the current mesh, rendered once and cached."""
        key = (id(self._scene), int(seed))
        if getattr(self, "_ambient_cache", (None,))[0] != key:
            self._ambient_cache = (key, self.render_ambient(seed=seed))
        return self._ambient_cache[1]

    def capture(self, patterns, *, camera, ambient: float = 0.0, seed: int = 0, first_index: int = 0,
                progress=None) -> np.ndarray:
        """Camera frames of projector images: render, add ambient light, expose through `camera`.

        Parameters
        ----------
        patterns : PatternSpec or (K, Hp, Wp) / (Hp, Wp) float
        camera : facescan.sim.camera_model.CameraModel
        ambient : float
            Ambient radiance level (fraction of the projector's white at convergence).
        seed : int
            Seeds the render and the sensor noise; frame k's noise comes from
            ``(seed, first_index + k)``, so frames captured one by one equal a batch.
        first_index : int
            Index of the first image in its sequence (for one-by-one streaming).

        Returns
        -------
        (K, H, W) float32 in [0, 1]: code value / (2**bit_depth - 1), as a capture stores it
        """
        if hasattr(patterns, "to_dict"):
            radiance = self.render_frames(None, patterns, seed=seed, progress=progress)
        else:
            radiance = self.render(patterns, seed=seed, progress=progress)
        if ambient < 0 or not np.isfinite(ambient):
            raise FacescanError(f"ambient level must be a finite number >= 0, got {ambient}")
        if ambient:
            radiance += np.float32(ambient) * self.ambient_image(seed=seed)[None]
        frames = np.empty(radiance.shape, np.float32)
        scale = np.float32(1.0 / camera.max_code)
        for k in range(len(radiance)):
            rng = np.random.default_rng([int(seed), int(first_index) + k])
            frames[k] = camera.capture(radiance[k], rng=rng).astype(np.float32) * scale
        return frames

    def capture_frame(self, spec, k: int, *, camera, ambient: float = 0.0, seed: int = 0) -> np.ndarray:
        """Frame `k` of pattern set `spec` alone (for streaming one frame at a time, e.g. through firmware).

        Equal to frame k of ``capture(spec, ...)`` with the same camera, ambient and seed.

        Returns
        -------
        (H, W) float32 in [0, 1]
        """
        from facescan.acquisition.patterns import generate_patterns

        if not 0 <= int(k) < spec.n_frames:
            raise FacescanError(f"frame index {k} is outside the pattern set (0..{spec.n_frames - 1})")
        cached = getattr(self, "_pattern_cache", (None, None))
        if cached[0] != spec:
            cached = (spec, generate_patterns(spec))
            self._pattern_cache = cached
        return self.capture(cached[1][int(k)], camera=camera, ambient=ambient, seed=seed, first_index=int(k))[0]

    def describe(self) -> dict:
        """JSON-ready description of the rig (geometry, rendering and projector settings)."""
        g = self.geometry
        return {"renderer": "mitsuba3", "variant": self.variant, "spp": self.spp, "skin": self.skin,
                "max_depth": self.max_depth, "camera_size": list(g.camera_size), "camera_fov_deg": g.camera_fov_deg,
                "projector_size": list(g.projector_size), "projector_fov_deg": g.projector_fov_deg,
                "baseline_mm": g.baseline_mm, "convergence_mm": g.convergence_mm,
                "projector_response": self.projector_response.to_dict()}


# ---------------------------------------------------------------------- scanning a simulated subject
DEFAULT_DISTANCE_MM = 640.0
DEFAULT_AMBIENT = 0.03


def resolve_expression(model, expression) -> tuple[str, dict]:
    """(name, {blendshape: weight}) from None, a standard expression name or a weights dict."""
    if expression is None:
        return "neutral", {}
    if isinstance(expression, str):
        from facescan.sim.subjects import standard_expressions

        table = {e.name: e for e in standard_expressions()}
        if expression not in table:
            raise FacescanError(f"unknown expression {expression!r}: give one of {', '.join(table)} or "
                                "blendshape weights NAME=W")
        return expression, dict(table[expression].weights)
    if isinstance(expression, dict):
        weights = {str(k): float(v) for k, v in expression.items()}
        model.expression_weights(weights)  # validates names and ranges
        return ("custom" if weights else "neutral"), weights
    raise FacescanError(f"expression must be None, a name or a dict of blendshape weights, got {type(expression).__name__}")


@lru_cache(maxsize=64)
def _skin_albedo(subject_seed: int, kind: str) -> np.ndarray:
    """(V,) float32 albedo of a subject ('subject') or the shared one ('shared'), read-only.

    A subject's skin is the same in every scan, and drawing it (distance fields to
    the lips and brows, marks, noise) is most of placing a subject (measured
    0.09 of 0.13 CPU-s), so a station scanning the same people again draws it once.
    """
    from facescan.sim.albedo import shared_albedo, subject_albedo
    from facescan.sim.face_model import FaceModel

    model = FaceModel.load()
    values = subject_albedo(model, subject_seed) if kind == "subject" else shared_albedo(model)
    values.setflags(write=False)
    return values


def subject_surface(subject_seed: int, *, expression=None, distance_mm: float = DEFAULT_DISTANCE_MM,
                    pose_deg=(0.0, 0.0, 0.0), shift_mm=(0.0, 0.0, 0.0), albedo: str = "subject"):
    """The subject's face mesh in the rig's camera frame.

    Returns
    -------
    surface : Surface
        Whole ICT mesh (face, head, mouth and eye sockets, teeth, eyeballs), mm, camera frame.
    labels : (m,) int16, the face-model region of each triangle
    info : dict, JSON-ready (subject seed, expression name and weights, pose)
    """
    from facescan.sim.face_model import FaceModel
    from facescan.sim.range_scanner import ScannerConfig, make_pose
    from facescan.sim.subjects import draw_subject

    model = FaceModel.load()
    subject = draw_subject(subject_seed)
    name, weights = resolve_expression(model, expression)
    if albedo not in ("subject", "shared"):
        raise FacescanError(f"albedo must be 'subject' or 'shared', got {albedo!r}")
    if not 150.0 <= distance_mm <= 5000.0:
        raise FacescanError(f"subject distance must be 150-5000 mm, got {distance_mm}")
    pose = make_pose(*pose_deg, shift_mm, config=ScannerConfig(distance_mm=float(distance_mm)))
    vertices = pose.apply(model.shape(subject.identity, weights))
    reflectance = _skin_albedo(int(subject.seed), albedo)
    surface = Surface(vertices, model.triangles, reflectance, meta={"frame": "camera", "units": "mm"})
    # A triangle's region is its first corner's (regions meet along vertex loops).
    labels = model.region[model.triangles[:, 0]].astype(np.int16)
    info = {"subject_seed": int(subject.seed), "expression": name, "weights": weights, "albedo": albedo,
            "mouth_open": float(weights.get("jawOpen", 0.0)) >= 0.3, "pose": pose.to_dict(),
            "distance_mm": float(distance_mm), "label_names": list(model.region_names)}
    return surface, labels, info


def scan_subject(out_dir, *, subject_seed: int, expression=None, resolution=(640, 480), projector=(1024, 768),
                 spp: int = 4, seed: int = 0, patterns=None, camera=None, ambient: float = DEFAULT_AMBIENT,
                 distance_mm: float = DEFAULT_DISTANCE_MM, pose_deg=(0.0, 0.0, 0.0), albedo: str = "subject",
                 skin: str = "diffuse", rig: SimulatedRig | None = None, overwrite: bool = False,
                 progress=None) -> Path:
    """Scan a simulated subject with the Mitsuba rig and write a capture directory.

    Parameters
    ----------
    out_dir : path
        The capture directory to write (refused if it exists and is not empty, unless `overwrite`).
    subject_seed : int
        Identity of the subject (`facescan.sim.subjects.draw_subject`).
    expression : None, str or dict
        Neutral, a standard expression name ('smile_mild', 'jaw_open_full', ...) or blendshape weights.
    resolution, projector : (int, int)
        Camera and projector (width, height), px.
    spp : int
        Samples per camera pixel.
    seed : int
        Render and sensor-noise seed.
    patterns : PatternSpec, optional
        Default `facescan.acquisition.patterns.default_spec(*projector)`.
    camera : facescan.sim.camera_model.CameraModel, optional
    ambient : float
        Ambient light level (see `SimulatedRig.capture`).
    pose_deg : (yaw, pitch, roll), degrees
        Head rotation about the neck (`facescan.sim.range_scanner.make_pose`).
    albedo : {'subject', 'shared'}
        The subject's own skin texture or the one shared by all subjects.
    skin : {'diffuse', 'glossy'}
        Skin reflectance (used when `rig` is None).
    rig : SimulatedRig, optional
        A rig to reuse (its geometry must match `resolution` and `projector`; its spp and skin are used).

    Returns
    -------
    Path of the capture directory (frames, capture.json, calibration.yaml, ground_truth.npz).
    """
    import time

    from facescan.acquisition.capture import GROUND_TRUTH_FILE, write_capture
    from facescan.acquisition.patterns import default_spec
    from facescan.sim.camera_model import CameraModel

    resolution = _size_pair(resolution, "camera resolution")
    projector = _size_pair(projector, "projector resolution")
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise FacescanError(f"{out_dir} exists and is not empty: choose a new capture folder, or overwrite it "
                            "(--overwrite, overwrite=True)")
    spec = patterns or default_spec(*projector)
    if tuple(spec.projector_size) != projector:
        raise FacescanError(f"the pattern spec is for a {spec.projector_width}x{spec.projector_height} projector, "
                            f"the rig's is {projector[0]}x{projector[1]}")
    camera = camera or CameraModel()
    if rig is None:
        rig = SimulatedRig(RigGeometry(camera_size=resolution, projector_size=projector), spp=spp, skin=skin)
    elif rig.geometry.camera_size != resolution or rig.geometry.projector_size != projector:
        raise FacescanError(f"the rig given is {rig.geometry.camera_size} / {rig.geometry.projector_size}, "
                            f"the scan asks for camera {resolution} and projector {projector}")
    timings = {}
    t = time.perf_counter()
    surface, labels, info = subject_surface(subject_seed, expression=expression, distance_mm=distance_mm,
                                            pose_deg=pose_deg, albedo=albedo)
    timings["subject"] = time.perf_counter() - t
    t = time.perf_counter()
    rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
    timings["scene"] = time.perf_counter() - t
    t = time.perf_counter()
    frames = rig.capture(spec, camera=camera, ambient=ambient, seed=seed, progress=progress)
    timings["render"] = time.perf_counter() - t
    t = time.perf_counter()
    truth = rig.ground_truth()
    timings["ground_truth"] = time.perf_counter() - t
    meta = {"source": "facescan.sim.mitsuba_rig", "subject": info, "rig": rig.describe(), "camera_model": camera.to_dict(),
            "ambient": float(ambient), "seed": int(seed), "timings_s": timings}
    t = time.perf_counter()
    out = write_capture(out_dir, frames, spec, calibration=rig.calibration,
                        ground_truth={"depth": truth.depth, "points": truth.points, "mask": truth.mask},
                        meta=meta, bit_depth=16, overwrite=overwrite)
    # The contract's three arrays plus the projector visibility and region labels, replaced atomically.
    tmp = out / (GROUND_TRUTH_FILE + ".partial.npz")
    truth.save(tmp)
    os.replace(tmp, out / GROUND_TRUTH_FILE)
    if camera.gamma != 1.0:
        _record_camera_gamma(out, camera.gamma)
    timings["write"] = time.perf_counter() - t
    return out


def _record_camera_gamma(capture_dir: Path, gamma: float) -> None:
    """Note a non-linear camera curve in capture.json's camera block (readers linearize with it)."""
    import json

    from facescan.acquisition.capture import CAPTURE_JSON

    index = capture_dir / CAPTURE_JSON
    doc = json.loads(index.read_text())
    doc["camera"]["gamma"] = float(gamma)
    tmp = index.with_name(CAPTURE_JSON + ".partial")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, index)


def _size_pair(value, what: str) -> tuple:
    try:
        w, h = (int(v) for v in value)
    except (TypeError, ValueError):
        raise FacescanError(f"{what} must be (width, height), got {value!r}") from None
    if not (8 <= w <= 8192 and 8 <= h <= 8192):
        raise FacescanError(f"{what} must be between 8x8 and 8192x8192 px, got {w}x{h}")
    return (w, h)
