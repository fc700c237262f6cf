"""The scanning station over the emulated serial rig: faults never leave a half scan enrolled, and never hang."""

import time

import numpy as np
import pytest

from facescan.station.pipeline import TimingLog
from facescan.sim.rigs import EmulatedSerialRig
from facescan.station.station import stream_jobs
from facescan.station.station import ISOLATED_STAGES, STAGES, ScanStation
from facescan.errors import FacescanError
from facescan.recognition.gallery import Gallery
from facescan.sim.firmware import FaultPlan
from facescan.sim.world import SimWorld


@pytest.fixture(scope="module")
def world(data_dir):
    return SimWorld(resolution=(320, 240), projector=(512, 384), spp=1)


def enroll_stream(world, gallery_path, faults, *, reply_timeout=1.0, retries=1, runs=2):
    rig = EmulatedSerialRig(world, faults=faults, reply_timeout=reply_timeout, retries=retries, exposure_us=1)
    log = TimingLog(None)
    try:
        with ScanStation(rig, gallery_path) as station:
            jobs = stream_jobs(world, runs=runs, action="enroll", name="subject", subject_seeds=[5, 6],
                               expressions=["neutral"])
            # Rig faults end in the capture, in this process: the processing stages stay in threads here
            # (worker processes are covered by the stream test below).
            done = station.stream(jobs, log=log, processes=False)
    finally:
        rig.close()
    return done, log


def test_disconnect_mid_scan_enrolls_nothing(world, tmp_path):
    gallery = tmp_path / "g.sqlite"
    done, log = enroll_stream(world, gallery, FaultPlan(disconnect_at=20))
    assert all(item.error and item.error.startswith("capture:") for item in done)
    assert "scan aborted at pattern" in done[0].error
    with Gallery.open(gallery) as g:
        assert len(g) == 0
    assert not any(r["stage"] == "match" for r in log.records if r.get("type") == "stage")


def test_stall_fails_within_the_configured_timeout(world, tmp_path):
    start = time.monotonic()
    done, _ = enroll_stream(world, tmp_path / "g.sqlite", FaultPlan(stall_s=30, stall_at=5), reply_timeout=0.5,
                            retries=1, runs=1)
    assert time.monotonic() - start < 20  # the stall is 30 s; (retries + 1) x timeout decides
    assert "no valid reply" in done[0].error


def test_budgets_must_name_real_stages(world, tmp_path):
    from facescan.sim.rigs import SimRig
    with pytest.raises(FacescanError, match="unknown stages"):
        ScanStation(SimRig(world), tmp_path / "g.sqlite", budgets={"geodesic": 1.0})
    assert len(STAGES) == 8


def test_station_refuses_a_file_that_is_not_a_gallery(world, tmp_path):
    from facescan.sim.rigs import SimRig
    path = tmp_path / "notes.sqlite"
    path.write_bytes(b"this is not a gallery" * 100)
    with pytest.raises(FacescanError):
        ScanStation(SimRig(world), path)
    assert path.read_bytes() == b"this is not a gallery" * 100  # nothing overwritten


def test_stages_drop_what_later_stages_do_not_need_and_keep_previews(world):
    """A scan that travels between worker processes carries megabytes, not the frames (the demo test streams one)."""
    from facescan.acquisition.patterns import default_spec
    from facescan.sim.rigs import SimRig
    from facescan.station.station import ScanJob, decode_stage, mask_stage, surface_stage
    rig = SimRig(world)
    world.place(6)
    job = ScanJob(action="identify", capture=rig.capture(default_spec(*rig.calibration.projector_size)))
    job = decode_stage(job)
    assert job.capture is None and job.grid is not None and job.frame.shape == (240, 320)
    assert job.frame.dtype == np.float32 and job.capture_meta["rig"] == "sim"
    job = surface_stage(job)
    assert job.grid is None and job.surface is not None and job.depth.shape == (240, 320)
    assert np.isfinite(job.depth).any() and np.isnan(job.depth).any()  # face in depth, background NaN
    job = mask_stage(job)
    assert job.surface is None and job.crop is not None and job.landmarks is not None
    result = ScanStation.result_of(job)
    assert result.frame is job.frame and result.depth is job.depth


def test_isolated_stage_functions_can_travel_to_worker_processes(world, tmp_path):
    import pickle
    from facescan.sim.rigs import SimRig
    station = ScanStation(SimRig(world), tmp_path / "g.sqlite")
    for stage in station.stages():
        if stage.isolate:
            assert pickle.loads(pickle.dumps(stage.func)) is not None
    assert {s.name for s in station.stages() if s.isolate} == set(ISOLATED_STAGES)


def test_default_budgets_add_up_to_the_per_scan_target():
    from facescan.station.station import DEFAULT_BUDGETS, PER_SCAN_TARGET_S
    processing = sum(v for k, v in DEFAULT_BUDGETS.items() if k != "capture")
    assert processing == pytest.approx(PER_SCAN_TARGET_S)
    assert set(DEFAULT_BUDGETS) == set(STAGES)


def test_stages_far_inside_their_budgets_yield_to_those_near_theirs(world, tmp_path):
    from facescan.sim.rigs import SimRig
    from facescan.station.station import DEFAULT_BUDGETS, YIELDING_STAGES
    stages = {s.name: s for s in ScanStation(SimRig(world), tmp_path / "g.sqlite").stages()}
    assert set(YIELDING_STAGES) <= set(ISOLATED_STAGES)
    yielding = [n for n in ISOLATED_STAGES if stages[n].yield_steps > 0]
    others = [n for n in ISOLATED_STAGES if stages[n].yield_steps == 0]
    assert yielding and others
    # Every yielding stage has a larger budget than every stage it yields to.
    assert min(DEFAULT_BUDGETS[n] for n in yielding) > max(DEFAULT_BUDGETS[n] for n in others)


@pytest.fixture(scope="module")
def decision_signatures(tmp_path_factory, data_dir):
    """Decision-matcher signatures of 4 subjects' neutral and expressive scans (virtual scanner, real crops)."""
    from facescan.station.station import DECISION_MATCHER
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import canonize
    from facescan.recognition.matchers import get_matcher
    from facescan.sim.dataset import generate_dataset

    dataset = tmp_path_factory.mktemp("decision")
    manifest = generate_dataset(dataset, subjects=4, twins=0, expressions=1, seed=11, progress=False)
    matcher = get_matcher(DECISION_MATCHER)
    return {(scan["subject"], scan["expression"] == "neutral"):
            matcher.signature(canonize(read_ply(dataset / scan["file"]), space="rigid", n_points=1200))
            for scan in manifest["scans"]}


def test_identify_below_a_cohort_ranks_by_the_first_stage_then_by_the_decision_matcher(world, tmp_path,
                                                                                       decision_signatures):
    from facescan.sim.rigs import SimRig
    from facescan.station.station import DECISION_MATCHER
    from facescan.recognition.matchers import MIN_COHORT

    signatures = decision_signatures
    with ScanStation(SimRig(world), tmp_path / "g.sqlite", threshold=0.0) as station:
        assert station.matcher_name == DECISION_MATCHER == "rerank-rigid"
        for subject in range(4):
            station.decide("enroll", signatures[(subject, True)], name=f"p{subject}")
            for probe_subject in range(subject + 1):
                result = station.decide("identify", signatures[(probe_subject, False)])
                assert result["name"] == f"p{probe_subject}", result
                expected = "rigid-upper" if subject + 1 < MIN_COHORT else "rerank-rigid"
                assert result["matcher"] == expected
        # A full cohort: verification is on the normalized scale, the right name scores below every other.
        own = station.decide("verify", signatures[(2, False)], name="p2")["score"]
        others = [station.decide("verify", signatures[(2, False)], name=f"p{k}")["score"] for k in (0, 1, 3)]
        assert own < min(others)


def test_verify_with_a_cohort_matcher_refuses_a_gallery_too_small_to_normalize(world, tmp_path, decision_signatures):
    from facescan.sim.rigs import SimRig

    with ScanStation(SimRig(world), tmp_path / "g.sqlite", threshold=0.0) as station:
        station.decide("enroll", decision_signatures[(0, True)], name="p0")
        with pytest.raises(FacescanError, match=">= 3 gallery"):
            station.decide("verify", decision_signatures[(0, False)], name="p0")
