"""The simulated world in front of the rig: who stands there, and what the camera sees when a pattern is shown.

`SimWorld` holds one Mitsuba rig (`facescan.sim.mitsuba_rig.SimulatedRig`, scene loaded
once), the camera model and the ambient light, and the subject currently in
view. `expose(pattern, index)` renders what the camera records while the
projector shows `pattern`: the in-process `facescan.acquisition.rig.SimRig` calls it for
every pattern, and the emulated firmware calls it from TRIGGER through
`FirmwareCamera`, with whatever pattern the host last told it to SHOW, so a host
that drives the sequence wrongly gets wrong frames, as on hardware.
"""

from __future__ import annotations

import threading

import numpy as np

from facescan.acquisition import framing as fr
from facescan.errors import FacescanError


class SimWorld:
    """A subject in front of the simulated rig.

    Parameters
    ----------
    resolution, projector : (int, int)
        Camera and projector (width, height), px.
    spp : int
        Samples per pixel of each render.
    ambient : float
        Ambient light, as a fraction of the projector's white at the convergence distance.
    seed : int
        Seeds renders and sensor noise; each exposure draws its own from (seed, exposure number).
    """

    def __init__(self, *, resolution=(640, 480), projector=(1024, 768), spp: int = 4, ambient: float | None = None,
                 seed: int = 0, albedo: str = "subject"):
        from facescan.sim.camera_model import CameraModel
        from facescan.sim.mitsuba_rig import DEFAULT_AMBIENT, RigGeometry, SimulatedRig

        self.rig = SimulatedRig(RigGeometry(camera_size=tuple(resolution), projector_size=tuple(projector)), spp=spp)
        self.camera = CameraModel()
        self.ambient = DEFAULT_AMBIENT if ambient is None else float(ambient)
        self.seed = int(seed)
        self.albedo = albedo
        self.subject_info: dict | None = None
        self._placements = 0  # each subject placed is a new scene: new noise, no stale frames
        self._frames: dict = {}
        self._lock = threading.Lock()  # one render at a time: Mitsuba's scene is shared

    @property
    def calibration(self):
        return self.rig.calibration

    def place(self, subject_seed: int, *, expression=None, pose_deg=(0.0, 0.0, 0.0)) -> dict:
        """Put subject `subject_seed` with `expression` (None, a standard name or weights) in view."""
        from facescan.sim.mitsuba_rig import subject_surface

        surface, labels, info = subject_surface(subject_seed, expression=expression, pose_deg=pose_deg, albedo=self.albedo)
        with self._lock:
            self.rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
            self.subject_info = info
            self._placements += 1
            self._frames = {}
        return info

    def expose(self, patterns: np.ndarray, index: int, *, key=None) -> np.ndarray:
        """(H, W) float32 in [0, 1]: the camera frame while the projector shows ``patterns[index]``.

        `patterns` (K, Hp, Wp) is the loaded pattern set and `key` identifies it.
        The Mitsuba rig renders three projector images per render (one per colour
        channel), so the frame is rendered together with its two neighbours in
        the set and those are kept: the scene is deterministic, so a kept frame is
        exactly the render of that pattern whenever it is shown.
        """
        if self.subject_info is None:
            raise FacescanError("nobody is in front of the simulated rig: call place(subject_seed) first")
        patterns = np.asarray(patterns, np.float32)
        if not 0 <= index < len(patterns):
            raise FacescanError(f"pattern {index} of a set of {len(patterns)}")
        first = index - index % 3
        cache_key = (self._placements, key if key is not None else id(patterns), first)
        with self._lock:
            if cache_key not in self._frames:
                self._frames = {cache_key: self.rig.capture(
                    patterns[first:first + 3], camera=self.camera, ambient=self.ambient,
                    seed=self.seed + 7919 * self._placements, first_index=first)}
            return self._frames[cache_key][index - first]

    def dark_frame(self) -> np.ndarray:
        """The camera frame with the projector blank (ambient light only)."""
        shape = self.rig.geometry.projector_size[::-1]
        return self.expose(np.zeros((1, *shape), np.float32), 0, key="blank")

    def ground_truth(self) -> dict:
        truth = self.rig.ground_truth()
        return {"depth": truth.depth, "points": truth.points, "mask": truth.mask}


class FirmwareCamera:
    """The emulated firmware's link to the simulated camera: on TRIGGER, render the shown pattern into the spool.

    Use as the firmware's ``on_expose``; the host's `SimulatedCamera` reads the
    frame with the same number from the same `FrameSpool`.
    """

    def __init__(self, world: SimWorld, spool):
        self.world = world
        self.spool = spool
        self._spec_key = None
        self._patterns = None

    def __call__(self, spec: dict | None, pattern_index: int, frame_counter: int) -> None:
        from facescan.acquisition.patterns import PatternSpec, generate_patterns

        key = repr(sorted((spec or {}).items()))
        if key != self._spec_key:
            self._patterns = generate_patterns(PatternSpec.from_dict(spec))
            self._spec_key = key
        if pattern_index == fr.BLANK_PATTERN:
            frame = self.world.dark_frame()
        else:
            frame = self.world.expose(self._patterns, pattern_index, key=key)
        self.spool.put(frame_counter, frame)
