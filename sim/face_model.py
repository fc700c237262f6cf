"""The ICT linear face model, loaded from `$FACESCAN_DATA/ict-facekit/` and converted to millimetres.

A face is ``neutral + identity_modes.T @ w_id + expression_modes.T @ w_ex``
(the format contract is that folder's README). Axes are the model's own:
+y up, +z out of the face, x = 0 the plane of symmetry; units here are mm.

`FaceModel.load()` reads the archive once (about 0.4 s, 600 MB as float32);
`FaceModel.shape(...)` is then cheap and pure. Only the scanner-visible part of
the head is kept by default (`region` face, head_neck and the mouth/eye
sockets), which is what a frontal scanner can see.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from facescan.errors import FacescanError
from facescan.settings import data_file

MODEL_FILE = "ict-facekit/ict_face_model.npz"
CM_TO_MM = 10.0
NOSE_TIP_LANDMARK = 30  # Multi-PIE 68-point index of the nose tip (0-based)
REQUIRED_ARRAYS = ("neutral", "triangles", "region", "region_names", "narrow_face_last_vertex",
                   "landmarks_multipie68", "identity_modes", "expression_modes", "expression_names", "units")


@dataclass(frozen=True)
class FaceModel:
    """The ICT face model in mm.

    Attributes
    ----------
    neutral : (V, 3) float32, mm
    triangles : (T, 3) int64
    identity_modes : (100, V, 3) float32, mm per unit weight (one standard deviation)
    expression_modes : (53, V, 3) float32, mm at full blendshape strength
    expression_names : tuple[str, ...]
    region : (V,) int8, index into `region_names`
    region_names : tuple[str, ...]
    narrow_face_last_vertex : int
        Vertices 0..this are the model's narrow face area.
    landmarks_68 : (68,) int64, vertex index of each Multi-PIE landmark
    """

    neutral: np.ndarray
    triangles: np.ndarray
    identity_modes: np.ndarray
    expression_modes: np.ndarray
    expression_names: tuple
    region: np.ndarray
    region_names: tuple
    narrow_face_last_vertex: int
    landmarks_68: np.ndarray

    @staticmethod
    def load() -> "FaceModel":
        """The model from the data folder (cached per process; the arrays are read-only)."""
        return _load_model()

    @property
    def n_identity(self) -> int:
        return len(self.identity_modes)

    def expression_index(self, name: str) -> int:
        try:
            return self.expression_names.index(name)
        except ValueError:
            raise FacescanError(f"unknown blendshape {name!r}; the model has: {', '.join(self.expression_names)}") from None

    def shape(self, identity: np.ndarray, expression: dict | np.ndarray | None = None) -> np.ndarray:
        """Vertices (V, 3) float64 in mm for identity weights (k <= 100,) and blendshape weights.

        `expression` is a {blendshape name: weight in [0, 1]} dict or a (53,) array.
        """
        identity = np.asarray(identity, dtype=np.float32).reshape(-1)
        if identity.size > self.n_identity:
            raise FacescanError(f"{identity.size} identity weights given; the model has {self.n_identity} modes")
        vertices = self.neutral + np.tensordot(identity, self.identity_modes[: identity.size], axes=1)
        weights = self.expression_weights(expression)
        active = np.flatnonzero(weights)
        if active.size:
            vertices = vertices + np.tensordot(weights[active], self.expression_modes[active], axes=1)
        return vertices.astype(np.float64)

    def expression_weights(self, expression: dict | np.ndarray | None) -> np.ndarray:
        """(53,) float32 blendshape weights from a name->weight dict, an array or None (neutral)."""
        weights = np.zeros(len(self.expression_names), dtype=np.float32)
        if expression is None:
            return weights
        if isinstance(expression, dict):
            for name, value in expression.items():
                weights[self.expression_index(name)] = value
        else:
            weights[:] = np.asarray(expression, dtype=np.float32).reshape(-1)
        if not np.isfinite(weights).all() or weights.min() < 0 or weights.max() > 1:
            raise FacescanError("blendshape weights must be finite and in [0, 1]")
        return weights

    def region_mask(self, *names: str) -> np.ndarray:
        """(V,) bool: vertices in any of the named regions."""
        unknown = set(names) - set(self.region_names)
        if unknown:
            raise FacescanError(f"unknown model regions {sorted(unknown)}; known: {self.region_names}")
        codes = [self.region_names.index(n) for n in names]
        return np.isin(self.region, codes)

    @property
    def nose_tip_vertex(self) -> int:
        return int(self.landmarks_68[NOSE_TIP_LANDMARK])


@lru_cache(maxsize=1)
def _load_model() -> FaceModel:
    path = data_file(MODEL_FILE)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in REQUIRED_ARRAYS if name not in data.files]
            if missing:
                raise FacescanError(f"{path} lacks arrays {missing}: it is not the ICT face model archive "
                                    "described in ict-facekit/README.md")
            units = str(data["units"])
            if units != "cm":
                raise FacescanError(f"{path} says its units are {units!r}; the format contract is 'cm'")
            arrays = {name: data[name] for name in REQUIRED_ARRAYS}
    except (OSError, ValueError) as error:
        if isinstance(error, FacescanError):
            raise
        raise FacescanError(f"{path} could not be read as a NumPy archive ({error}); restore the file") from None
    model = FaceModel(
        neutral=arrays["neutral"].astype(np.float32) * CM_TO_MM,
        triangles=arrays["triangles"].astype(np.int64),
        identity_modes=arrays["identity_modes"].astype(np.float32) * CM_TO_MM,
        expression_modes=arrays["expression_modes"].astype(np.float32) * CM_TO_MM,
        expression_names=tuple(str(n) for n in arrays["expression_names"]),
        region=arrays["region"].astype(np.int8),
        region_names=tuple(str(n) for n in arrays["region_names"]),
        narrow_face_last_vertex=int(arrays["narrow_face_last_vertex"]),
        landmarks_68=arrays["landmarks_multipie68"].astype(np.int64),
    )
    for array in (model.neutral, model.identity_modes, model.expression_modes, model.triangles):
        array.setflags(write=False)
    return model
