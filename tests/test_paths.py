"""The two acquisition paths agree: a Mitsuba coded-light scan is identified against a virtual-scanner gallery.

Subjects A and B (`facescan.sim.subjects.draw_subject`) are scanned neutral by the virtual range scanner
(`facescan.sim.dataset.scan_expression`, its default 640x480 camera, random small head pose, defects) to
form the gallery, and by the Mitsuba rig (`facescan.sim.mitsuba_rig.scan_subject` at 320x240, 1 spp, its
own camera and frontal pose), reconstructed from the rendered frames
(`facescan.acquisition.reconstruct.reconstruct`). Both go through `facescan.recognition.canonize.canonize`.
Different intrinsics, distance, pose and sampling must not matter; units, frames or a
distorted reconstruction would: with the Mitsuba surface scaled by 1.05 (a calibration scale
slip) every test here fails (own-subject rigid distance 1.0 mm against 0.3 mm, ICP RMS 0.9 mm).
"""

import json
import math

import numpy as np
import pytest

SUBJECT_SEEDS = (11, 12)  # A, B
POINTS = 1000  # canonical-form size: small for speed; the benchmark uses the default 2500
MARGIN_RIGID = 0.5  # own-subject rigid ICP distance must be below half the other subject's (measured ~0.2)

pytestmark = pytest.mark.slow  # every test shares four scans, two of them rendered by Mitsuba and decoded


@pytest.fixture(scope="module")
def scans(tmp_path_factory, face_model):
    """{(path, seed): (Surface, pose dict)} for both subjects on both paths (neutral)."""
    from facescan.acquisition.reconstruct import reconstruct
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import PlannedSubject, scan_expression
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, scan_subject
    from facescan.sim.range_scanner import ScannerConfig
    from facescan.sim.subjects import draw_subject, standard_expressions

    neutral = standard_expressions()[0]
    rig = SimulatedRig(RigGeometry(camera_size=(320, 240)), spp=1)
    out = {}
    for index, seed in enumerate(SUBJECT_SEEDS):
        planned = PlannedSubject(index, draw_subject(seed), None, None)
        surface, record = scan_expression(face_model, planned, 0, neutral, subject_albedo(face_model, seed), seed=3,
                                          config=ScannerConfig())
        out["virtual", seed] = (surface, record["pose"])
        capture = scan_subject(tmp_path_factory.mktemp(f"mitsuba{seed}") / "capture", subject_seed=seed,
                               resolution=(320, 240), seed=5, rig=rig)
        surface, report = reconstruct(capture)
        assert report["median_error_mm"] < 0.3, report  # the reconstruction itself is sound
        pose = json.loads((capture / "capture.json").read_text())["meta"]["subject"]["pose"]
        out["mitsuba", seed] = (surface, pose)
    return out


@pytest.fixture(scope="module")
def forms(scans):
    """{(path, seed, method): CanonicalForm} for the rigid baseline (the geodesic-mask crop itself).

    The default R^3 matcher is not asserted here: on these scans its own-subject distance varies
    as much between two virtual-scanner scans of one face as between the paths (the numbers are in
    benchmarks/bench_paths.py's docstring and output), so a rank-1 test of it would test the matcher,
    not whether the acquisition paths agree.
    """
    from facescan.recognition.canonize import canonize

    return {(path, seed, method): canonize(surface, space=method, n_points=POINTS)
            for (path, seed), (surface, _) in scans.items() for method in ("rigid",)}


def _matrix(forms, method, matcher_name, probe_path, gallery_path):
    """(2, 2) dissimilarities: rows probes A, B from `probe_path`, columns gallery A, B from `gallery_path`."""
    from facescan.recognition.matchers import dissimilarity_matrix, get_matcher

    matcher = get_matcher(matcher_name)
    probes = [matcher.signature(forms[probe_path, s, method]) for s in SUBJECT_SEEDS]
    gallery = [matcher.signature(forms[gallery_path, s, method]) for s in SUBJECT_SEEDS]
    return dissimilarity_matrix(matcher, probes, gallery)


def test_mitsuba_probe_rigidly_matches_its_virtual_gallery_entry_with_margin(forms):
    from facescan.recognition.matchers import default_matcher

    D = _matrix(forms, "rigid", default_matcher("rigid"), "mitsuba", "virtual")
    for i in range(2):
        own, other = D[i, i], D[i, 1 - i]
        assert own < MARGIN_RIGID * other, f"probe {SUBJECT_SEEDS[i]}: own {own:.3f} mm vs other {other:.3f} mm"
        assert own < 1.0  # mm: the same face, measured two ways, is within scan noise


def test_virtual_probe_rigidly_matches_its_mitsuba_gallery_entry_with_margin(forms):
    """The reverse direction: a Mitsuba-rig gallery identifies virtual-scanner probes."""
    from facescan.recognition.matchers import default_matcher

    D = _matrix(forms, "rigid", default_matcher("rigid"), "virtual", "mitsuba")
    for i in range(2):
        assert D[i, i] < MARGIN_RIGID * D[i, 1 - i], D


def test_paths_share_units_and_frames(forms, scans):
    """ICP of the Mitsuba crop onto the virtual one recovers the known relative head pose, at sub-mm RMS."""
    from facescan.geometry.measures import vertex_normals
    from facescan.recognition.icp import IcpTarget, icp

    seed = SUBJECT_SEEDS[0]
    src_form, dst_form = forms["mitsuba", seed, "rigid"], forms["virtual", seed, "rigid"]
    src, dst = src_form.surface_points, dst_form.surface_points
    target = IcpTarget.build(dst, vertex_normals(dst, dst_form.faces))
    nose_src = src[src_form.landmarks["nose_tip"]]
    nose_dst = dst[dst_form.landmarks["nose_tip"]]
    fit = icp(src, target, translation=nose_dst - nose_src, iterations=60, trim=0.9)
    assert fit.rms < 0.6, fit.rms
    pose_m, pose_v = scans["mitsuba", seed][1], scans["virtual", seed][1]
    Rm, tm = np.array(pose_m["R"]), np.array(pose_m["t_mm"])
    Rv, tv = np.array(pose_v["R"]), np.array(pose_v["t_mm"])
    R_true = Rv @ Rm.T
    t_true = tv - R_true @ tm
    angle = math.degrees(math.acos(np.clip((np.trace(fit.rotation @ R_true.T) - 1) / 2, -1, 1)))
    assert angle < 0.5, angle
    at_nose = (fit.rotation @ nose_src + fit.translation) - (R_true @ nose_src + t_true)
    assert np.linalg.norm(at_nose) < 0.5, at_nose
