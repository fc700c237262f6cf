"""The scanning station: a rig, a gallery and the stages between them, for the console, `stream` and the demo.

The stages of one scan, each a plain function of the previous one's output
(so each can be timed alone and run as a pipeline stage):

=========== =============================================== ================================
stage       function (on a `ScanJob`, then the plain one)   gives
=========== =============================================== ================================
capture     ``Rig.capture(spec)``                           Capture (frames, spec, calibration)
decode      `decode_stage`: `decode_and_triangulate`        RangeGrid, mm, camera frame
surface     `surface_stage`: `surface_from_grid`            cleaned Surface
mask        `mask_stage`: `landmarks_and_mask`              (FaceCrop, Landmarks)
geodesics   `geodesics_stage`: ``geodesics.all_pairs``      (n, n) geodesic distances, mm
embedding   `embedding_stage`: `embed_crop`                 CanonicalForm
signature   `signature_stage`: ``Matcher.signature``        Signature
match       `ScanStation.decide`                            decision dict (enroll/identify/verify)
=========== =============================================== ================================

`ScanStation.scan()` runs them one after another for the console;
`ScanStation.stream()` runs them as a `facescan.station.pipeline.StreamingPipeline`,
capture of scan k+1 overlapping the processing of scan k. There the capture
(it holds the rig), the decoder (numba, GIL-free, and it reads the 56 MB of
frames where they already are) and the match (a few ms against the gallery)
run in threads of this process; surface, mask, geodesics, embedding and
signature each run in a worker process of their own (`Stage.isolate`), so their
Python and numpy work neither waits for the capture's GIL nor makes it wait.
For that, those stage functions are module-level (`surface_stage`, ...) and a
scan drops what later stages do not need (the frames after decoding, the range
grid after meshing, the full surface after cropping), keeping small previews.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Callable

import numpy as np

from facescan.acquisition.capture import Capture
from facescan.acquisition.patterns import PatternSpec, default_spec
from facescan.station.pipeline import WORKER_NICENESS, Stage, StageWorkers, StreamingPipeline, TimingLog
from facescan.geometry.surface import RangeGrid, Surface
from facescan.errors import FacescanError

# The decision matcher, measured on the simulated database (db30, all 780 expressive probes, crops of
# N = 2500, benchmarks/bench_recognition.py): rigid ICP on the 45 mm geodesic disc around the sellion
# over the whole gallery, its best 3 re-ordered by whole-crop trimmed ICP + the disc's residual:
# rank-1 error 0.77 % (every error a twin), against 2.69 % for the disc alone; about 0.2 CPU-s per
# probe against 6-10 enrolled (the fully fused 'fusion-rigid' costs 0.3-0.5 s for the same rank-1).
# Its scores are normalized over the gallery, which needs 3 enrolled people: below that the station
# ranks by the first stage alone (`facescan.recognition.matchers.MIN_COHORT`). The best canonical-form signature ('disc', the nose
# disc re-embedded in R^3) is computed and enrolled beside it.
DECISION_MATCHER = "rerank-rigid"
FORM_MATCHER = "disc"

STAGES = ("capture", "decode", "surface", "mask", "geodesics", "embedding", "signature", "match")

# Seconds per stage, from one stated per-scan target: the paper's system, "overall processing time
# about 5 sec" (Sec. VI), stage by stage. A stage doing work the paper times gets the paper's time for
# it; work the paper does not time gets the paper's time for the operation it repeats; the match gets
# what remains of the 5 s. Nothing here is fitted to what this code measures.
#   decode     0.10 s: issue 3's figure for decode + triangulation of a 640x480 capture (the paper's
#              0.90 s includes its acquisition)
#   surface    0.33 s: the paper's smoothing (meshing the range grid is ours, and cheap)
#   mask       0.36 s: subsampling 0.08 + geodesic mask 0.10 + cropping 0.08 s, plus 0.10 s for the
#              automatic landmarks (the paper cut the lips by hand; finding them is distance fields and
#              a few searches on the surface, which the paper's geodesic-mask time stands for)
#   geodesics  1.60 s: FMM;   embedding  2.08 s: 40 SMACOF iterations
#   signature  0.10 s: the decision signature is a geodesic disc around the sellion, i.e. the paper's
#              geodesic-mask computation again. Enrollment also computes the re-embedded canonical form
#              enrolled beside it (`FORM_MATCHER`): enroll scans are expected over this budget, probes not.
#   match      0.43 s: the rest of 5 s (the paper's < 5 ms was one moment comparison; ours is ICP
#              against the whole gallery)
#   capture    10 s: issue 3's figure for a full simulated scan (rendering every pattern); not processing
DEFAULT_BUDGETS = {"capture": 10.0, "decode": 0.10, "surface": 0.33, "mask": 0.36, "geodesics": 1.6,
                   "embedding": 2.08, "signature": 0.10, "match": 0.43}
PER_SCAN_TARGET_S = 5.0  # the paper's end-to-end processing; the processing budgets above sum to it

# Stages that run in worker processes when streaming (see the module docstring).
ISOLATED_STAGES = ("surface", "mask", "geodesics", "embedding", "signature")
# Isolated stages with most time to spare under their budget yield the CPU to the others: streamed, the
# CPU is nearly saturated and a stage that waits for a core waits in wall time. Measured CPU per scan
# (bench_stream, 640x480): geodesics 0.77 s of 1.6, embedding 0.38 of 2.08, against surface 0.18 of 0.33
# and mask 0.28 of 0.36, so a queueing delay of a few hundred ms breaks the latter, not the former.
YIELDING_STAGES = {"geodesics": 3, "embedding": 3}


# ------------------------------------------------------------------ the stages

def decode_and_triangulate(capture: Capture) -> RangeGrid:
    """Frames -> projector coordinates -> points: the range grid of one capture (needs its calibration)."""
    from facescan.acquisition.decoding import decode
    from facescan.acquisition.triangulation import triangulate

    if capture.calibration is None:
        raise FacescanError("the capture has no calibration: give the rig's calibration file (--calib)")
    decoded = decode(capture.frames, capture.spec)
    return triangulate(decoded, capture.calibration)


def surface_from_grid(grid: RangeGrid) -> Surface:
    """Range grid -> triangle mesh -> spike removal, hole filling, smoothing."""
    from facescan.recognition.clean import clean

    return clean(grid.to_surface())


def landmarks_and_mask(surface: Surface):
    """Nose tip, sellion, lips; the geodesic mask crop with its lip cut: (FaceCrop, Landmarks)."""
    from facescan.recognition.canonize import crop_stage, landmarks_stage

    landmarks = landmarks_stage(surface)
    return crop_stage(surface, landmarks), landmarks


def embed_crop(crop, landmarks, distances: np.ndarray, *, space: str = "r3", radius: float = math.inf):
    """Geodesic distances of the crop -> canonical form in `space` (R^3 with the paper's 40 SMACOF iterations)."""
    from facescan.recognition.canonize import assemble_form, embed_stage

    anchor = dict(crop.landmarks).get("nose_tip")
    # The distances come straight from the geodesics stage (symmetric, finite, zero diagonal by
    # construction), so the Euclidean embedder's matrix checks (~25 ms at N = 2500) are skipped.
    embedding = embed_stage(distances, space=space, radius=radius, anchor=anchor, check=False)
    return assemble_form(crop, landmarks, embedding, space=space, radius=radius)


# ------------------------------------------------------------------ the stages on a scan job
# Each takes the job, fills in its stage's output and drops what no later stage needs, so a scan that
# moves between worker processes carries megabytes, not the 56 MB of frames or a 50 MB distance matrix.

def decode_stage(job: "ScanJob") -> "ScanJob":
    """capture -> range grid; keeps the white frame as the preview and drops the frames."""
    capture = job.capture
    job.grid = decode_and_triangulate(capture)
    job.frame = np.array(capture.frames[capture.spec.white_index], dtype=np.float32)
    job.capture_meta = dict(capture.meta)
    job.capture = None
    return job


def surface_stage(job: "ScanJob") -> "ScanJob":
    """range grid -> cleaned surface; keeps the depth map as the preview and drops the grid."""
    grid = job.grid
    job.depth = np.where(grid.valid, grid.points[..., 2], np.nan).astype(np.float32)
    job.surface = surface_from_grid(grid)
    job.grid = None
    return job


def mask_stage(job: "ScanJob") -> "ScanJob":
    """cleaned surface -> (crop, landmarks); drops the full surface."""
    job.crop, job.landmarks = landmarks_and_mask(job.surface)
    job.surface = None
    return job


def geodesics_stage(job: "ScanJob") -> "ScanJob":
    """crop -> all-pairs geodesic distances, (n, n) float64 mm."""
    from facescan.recognition.geodesics import all_pairs

    job.distances = all_pairs(job.crop.surface)
    return job


def embedding_stage(job: "ScanJob", *, space: str = "r3", radius: float = math.inf) -> "ScanJob":
    """distances -> canonical form; drops the distances (50 MB at N = 2500)."""
    job.form = embed_crop(job.crop, job.landmarks, job.distances, space=space, radius=radius)
    job.distances = None
    return job


def signature_stage(job: "ScanJob", *, matcher: str, form_matcher: str | None = None) -> "ScanJob":
    """canonical form -> the decision signature; enrollment adds the canonical-form signature enrolled beside it.

    A probe only needs the decision matcher's signature (identify and verify compare that one), so the
    form matcher's, a re-embedding run to convergence, is computed for enrollment only.
    """
    job.signature = _matcher(matcher).signature(job.form)
    if job.action == "enroll" and form_matcher and form_matcher != matcher:
        job.form_signature = _matcher(form_matcher).signature(job.form)
    return job


@lru_cache(maxsize=None)
def _matcher(name: str):
    """One matcher object per name and process (they keep per-signature caches)."""
    from facescan.recognition.matchers import get_matcher

    return get_matcher(name)


# ------------------------------------------------------------------ one scan in flight

@dataclass
class ScanJob:
    """One scan moving through the stages: what was asked, and what each stage made of it."""

    action: str = "identify"            # 'capture', 'enroll', 'identify' or 'verify'
    name: str | None = None              # who to enroll / verify
    before_capture: Callable[[], None] | None = None  # the simulated world's "subject steps in"
    label: dict = field(default_factory=dict)  # ground truth of a simulated scan, for reports
    capture: Capture | None = None
    grid: RangeGrid | None = None
    surface: Surface | None = None
    crop: object = None
    landmarks: object = None
    distances: np.ndarray | None = None
    form: object = None
    signature: object = None
    form_signature: object = None        # the canonical-form signature enrolled beside the decision one
    decision: dict | None = None
    timings: dict = field(default_factory=dict)
    frame: np.ndarray | None = None      # preview: the white frame, (H, W) float32, kept when frames are dropped
    depth: np.ndarray | None = None      # preview: depth along camera z, (H, W) float32 mm, NaN where invalid
    capture_meta: dict = field(default_factory=dict)


@dataclass
class ScanResult:
    """What the console shows of a finished scan."""

    frame: np.ndarray | None
    depth: np.ndarray | None
    timings: dict
    decision: dict | None
    job: ScanJob | None = None


class ScanStation:
    """A rig, a gallery file and the recognition stages, with a budget per stage.

    Parameters
    ----------
    rig : facescan.acquisition.rig.Rig
    gallery_path : path
        SQLite gallery (created if missing).
    spec : PatternSpec, optional
        Default: `default_spec` at the rig's projector size.
    matcher : str, optional
        Matcher that decides (default `DECISION_MATCHER`, the best measured system).
    form_matcher : str, optional
        Canonical-form matcher whose signature is enrolled beside it (default `FORM_MATCHER`).
    threshold : float, optional
        Verification threshold (default: the gallery's stored one).
    budgets : dict, optional
        Seconds per stage (defaults: `DEFAULT_BUDGETS`).
    worker_niceness : int, optional
        Scheduling priority of the stage worker processes below this one's
        (default `facescan.station.pipeline.WORKER_NICENESS`: the capture comes first).
    """

    def __init__(self, rig, gallery_path: str | Path, *, spec: PatternSpec | None = None, matcher: str | None = None,
                 form_matcher: str | None = None, threshold: float | None = None, budgets: dict | None = None,
                 space: str = "r3", radius: float = math.inf, worker_niceness: int = WORKER_NICENESS):
        from facescan.recognition.gallery import Gallery, gallery_location
        from facescan.recognition.matchers import get_matcher

        self.rig = rig
        self.gallery_path = gallery_location(gallery_path)
        Gallery.open(self.gallery_path, create=True).close()  # refuse a non-gallery file now, not mid-scan
        self.spec = spec or default_spec(*rig.calibration.projector_size)
        self.space, self.radius = space, radius
        self.matcher_name = matcher or DECISION_MATCHER
        self.matcher = get_matcher(self.matcher_name)
        self.form_matcher_name = form_matcher or FORM_MATCHER
        get_matcher(self.form_matcher_name)  # an unknown name fails here, not in a worker mid-stream
        self.threshold = threshold
        self.budgets = dict(DEFAULT_BUDGETS, **(budgets or {}))
        self._workers: StageWorkers | None = None
        self.worker_niceness = int(worker_niceness)
        unknown = set(self.budgets) - set(STAGES)
        if unknown:
            raise FacescanError(f"unknown stages in budgets: {sorted(unknown)}; stages are {', '.join(STAGES)}")

    # ------------------------------------------------------------------ stage wrappers on a job
    def _capture(self, job: ScanJob) -> ScanJob:
        if job.before_capture is not None:
            job.before_capture()
        job.capture = self.rig.capture(self.spec, progress=getattr(job, "_progress", None))
        job.before_capture = None  # done; and a closure could not travel to the worker processes
        job.__dict__.pop("_progress", None)
        return job

    def _match(self, job):
        job.decision = self.decide(job.action, job.signature, name=job.name, form=job.form,
                                   extra=[s for s in (job.form_signature,) if s is not None])
        return job

    def stages(self) -> list[Stage]:
        """The eight stages, with their budgets; the isolated ones are picklable module-level functions."""
        funcs = {"capture": self._capture, "decode": decode_stage, "surface": surface_stage, "mask": mask_stage,
                 "geodesics": geodesics_stage,
                 "embedding": partial(embedding_stage, space=self.space, radius=self.radius),
                 "signature": partial(signature_stage, matcher=self.matcher_name, form_matcher=self.form_matcher_name),
                 "match": self._match}
        return [Stage(name, funcs[name], self.budgets[name], isolate=name in ISOLATED_STAGES,
                      yield_steps=YIELDING_STAGES.get(name, 0)) for name in STAGES]

    # ------------------------------------------------------------------ decisions
    def decide(self, action: str, signature, *, name: str | None = None, form=None, extra=()) -> dict | None:
        """Enroll, identify or verify `signature` against the gallery; None for a plain capture.

        `extra` signatures (other matchers' of the same scan) are enrolled beside it.
        """
        from facescan.recognition.gallery import Gallery
        from facescan.recognition.matchers import dissimilarity_matrix

        if action == "capture":
            return None
        with Gallery.open(self.gallery_path) as gallery:
            if action == "enroll":
                if not name:
                    raise FacescanError("enroll needs a name")
                gallery.enroll(name, [signature, *extra],
                               form_meta={"n_points": int(form.n_points) if form is not None else None}, crop=form)
                return {"action": "enroll", "verdict": "ENROLLED", "name": name, "score": 0.0,
                        "matcher": self.matcher_name}
            if len(gallery) == 0:
                raise FacescanError(f"the gallery {self.gallery_path} is empty: enroll someone first")
            if action == "identify":
                matrix, decided_by = self._identify_matrix(len(gallery.signatures(signature.matcher)))
                ranked = gallery.identify(signature, matrix=matrix, top=3)
                best = ranked[0]
                return {"action": "identify", "verdict": "IDENTIFIED", "name": best.name, "score": best.score,
                        "ranked": [(m.name, m.score) for m in ranked], "matcher": decided_by}
            if action == "verify":
                if not name:
                    raise FacescanError("verify needs the name to verify against")
                # A cohort-normalized matcher scores the probe against everyone enrolled (its threshold is on
                # that scale); it refuses, with what to do, a gallery too small to be a cohort.
                cohort = getattr(self.matcher, "cohort_normalized", False)
                result = gallery.verify(name, signature, threshold=self.threshold,
                                        matrix=(lambda p, g: dissimilarity_matrix(self.matcher, p, g)) if cohort else None)
                return {"action": "verify", "verdict": "ACCEPT" if result.accepted else "REJECT", "name": name,
                        "score": result.score, "threshold": result.threshold, "matcher": self.matcher_name}
        raise FacescanError(f"unknown action {action!r}: capture, enroll, identify or verify")

    def _identify_matrix(self, enrolled: int):
        """(matrix(probes, gallery) -> scores, name of what decides) for `enrolled` signatures of the matcher.

        A cohort-normalized matcher needs `MIN_COHORT` enrolled signatures; below that the station ranks
        by its first component alone (raw dissimilarities of the same enrolled signatures), so an
        operator's first enrollments can already be identified.
        """
        from facescan.recognition.matchers import MIN_COHORT, dissimilarity_matrix

        matcher = self.matcher
        if getattr(matcher, "cohort_normalized", False) and enrolled < MIN_COHORT:
            first = matcher.components[0]
            return (lambda p, g: dissimilarity_matrix(first, [matcher.split(s)[0] for s in p],
                                                      [matcher.split(s)[0] for s in g])), first.name
        return (lambda p, g: dissimilarity_matrix(matcher, p, g)), self.matcher_name

    # ------------------------------------------------------------------ the console's entry points
    def rig_status(self) -> dict:
        from facescan.recognition.gallery import Gallery

        status = dict(self.rig.status())
        try:
            with Gallery.open(self.gallery_path) as gallery:
                status["enrolled"] = len(gallery)
        except FacescanError:
            status["enrolled"] = "?"
        status["gallery"] = self.gallery_path.name
        world = getattr(self.rig, "world", None)
        if world is not None and world.subject_info:
            info = world.subject_info
            status["in_view"] = f"simulated subject {info['subject_seed']}, {info['expression']}"
        return status

    def cycle_subjects(self, seeds, expressions=("neutral",)) -> None:
        """Simulated rigs: `next_subject()` steps through seeds x expressions (the console's 'n' key)."""
        world = getattr(self.rig, "world", None)
        if world is None:
            raise FacescanError("only a simulated rig has subjects to cycle through")
        self._cycle = [(s, e) for e in expressions for s in seeds]
        self._cycle_at = -1
        self.next_subject()

    def next_subject(self) -> str:
        seed, expression = self._cycle[(self._cycle_at + 1) % len(self._cycle)]
        self._cycle_at += 1
        info = self.rig.world.place(seed, expression=None if expression == "neutral" else expression)
        return f"simulated subject {info['subject_seed']}, {info['expression']}"

    def scan(self, action: str = "identify", *, name: str | None = None, progress=None,
             before_capture: Callable[[], None] | None = None) -> ScanResult:
        """One scan through every stage, one after another; raises on the first failing stage."""
        job = ScanJob(action=action, name=name, before_capture=before_capture)
        job._progress = progress
        for stage in self.stages():
            start = time.perf_counter()
            stage.func(job)
            job.timings[stage.name] = time.perf_counter() - start
        return self.result_of(job)

    def stream(self, jobs: list[ScanJob], *, log: TimingLog | None = None, streaming: bool = True,
               queue_size: int = 1, run_id: str | None = None, processes: bool = True):
        """Run `jobs` through the stages as a pipeline; returns the pipeline's finished items.

        ``processes=False`` keeps every stage in a thread of this process (see `ISOLATED_STAGES`).
        """
        stages = self.stages()
        if processes and streaming and self._workers is None:
            # kept for the station's later streams: imports paid once
            self._workers = StageWorkers(stages, niceness=self.worker_niceness)
        pipeline = StreamingPipeline(stages, queue_size=queue_size, log=log, streaming=streaming, run_id=run_id,
                                     processes=processes, workers=self._workers if processes else None)
        return pipeline.run(jobs)

    def close(self) -> None:
        """Stop the stage worker processes (the rig is the caller's to close)."""
        if self._workers is not None:
            self._workers.close()
            self._workers = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @staticmethod
    def result_of(job: ScanJob) -> ScanResult:
        frame, depth = job.frame, job.depth
        if frame is None and job.capture is not None:
            frame = job.capture.frames[job.capture.spec.white_index]
        if depth is None and job.grid is not None:
            depth = np.where(job.grid.valid, job.grid.points[..., 2], np.nan)
        return ScanResult(frame=frame, depth=depth, timings=dict(job.timings), decision=job.decision, job=job)


def stream_jobs(world, *, runs: int, action: str, name: str | None, subject_seeds, expressions):
    """The scan jobs of a stream: simulated rigs cycle through subjects x expressions."""
    jobs = []
    for k in range(runs):
        seed = subject_seeds[k % len(subject_seeds)]
        expression = expressions[(k // len(subject_seeds)) % len(expressions)]
        expression = None if expression == "neutral" else expression
        job_name = name if world is None or name is None else f"{name}-{seed}"
        place = None if world is None else (lambda s=seed, e=expression: world.place(s, expression=e))
        jobs.append(ScanJob(action=action, name=job_name, before_capture=place,
                            label={"subject_seed": seed, "expression": expression or "neutral"}))
    return jobs
