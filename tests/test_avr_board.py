"""The rig firmware on simavr: it fits the board, times its triggers exactly, recovers from a vanished host, and a scan
through it over the serial line reconstructs exactly like one through the Python emulation."""

import time

import numpy as np
import pytest

from facescan.acquisition import framing as fr
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.reconstruct import reconstruct
from facescan.acquisition.serial_rig import SerialRig
from facescan.calibration.model import save_calibration
from facescan.sim import avr_board
from facescan.sim.avr_board import AvrBoard, AvrBoardError, BoardObserver, SpoolFeeder, exposure_timing, read_pulses
from rig_devices import RawLine

PROJECTOR = (256, 192)


def test_firmware_fits_the_board(avr_build):
    size = avr_board.firmware_size(avr_build.elf)
    assert 0 < size["flash_bytes"] < size["flash_limit_bytes"] == 32768
    assert 0 < size["ram_static_bytes"] < size["ram_limit_bytes"] == 2048


def test_missing_tools_are_named_with_the_install_script(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(AvrBoardError, match="install-deps.sh") as error:
        avr_board.build_firmware()
    assert "avr-gcc" in str(error.value)


def test_exposures_are_timed_exactly_and_numbered_by_the_board(avr_build):
    widths = [50, 1000, 32768, 40000]
    with AvrBoard(build=avr_build) as board, SerialRig(board.port, reply_timeout=0.5) as rig:
        observer = BoardObserver(board.edges_path, board.uart_path)
        rig.hello()
        rig.load(3, {"n_frames": 3})
        for k, us in zip([2, 0, 1, 2], widths):
            rig.show(k)
            rig.trigger(us)
        rig.show(0xFFFF)
        rig.status()  # a reply after the last edges: the logs hold everything before it
        observer.update()
        pulses = read_pulses(board.edges_path)
    exposures = pulses[avr_board.CAMERA_PIN]
    assert len(exposures) == 4
    for (rise, fall), us in zip(exposures, widths):
        assert exposure_timing([(rise, fall)], us)["error_max_us"] == pytest.approx(0.0, abs=0.1)
    assert [(e.pattern, e.frame) for e in observer.numbered()] == [(2, 0), (0, 1), (1, 2), (2, 3)]
    # dark -> 0 -> 1 -> 2, 2 -> dark -> 0, 0 -> 1, 1 -> 2, 2 -> dark
    assert len(pulses[avr_board.PROJECTOR_PIN]) == 3 + 2 + 1 + 1 + 1


def test_exposure_timing_reports_error_and_jitter():
    cycles_per_us = avr_board.CPU_HZ // 1_000_000
    timing = exposure_timing([(0, 1000 * cycles_per_us), (5000, 5000 + 1002 * cycles_per_us)], 1000)
    assert timing["error_mean_us"] == pytest.approx(1.0) and timing["jitter_us"] == pytest.approx(1.0)
    assert timing["error_min_us"] == 0.0 and timing["error_max_us"] == pytest.approx(2.0)


@pytest.mark.slow
def test_host_vanishing_mid_frame_returns_the_board_to_idle(avr_build):
    """firmware/README.md: after a stalled frame, 5 s without a valid frame is a host gone: projector dark, IDLE."""
    with AvrBoard(build=avr_build) as board:
        with RawLine(board.port) as line:
            line.ask(0, fr.LOAD, fr.load_payload(4, '{"n_frames": 4}'))
            line.ask(1, fr.SHOW, fr.show_payload(2))
        avr_board.write_raw(board.port, fr.encode_frame(fr.Frame(2, fr.SHOW, fr.show_payload(3)))[:4])
        # The firmware's timeouts run on the simulated clock, which falls behind the wall clock when the cores
        # are busy: wait twice as long as the board needs, and ask nothing meanwhile (a frame would reset it).
        time.sleep(2 * (avr_board.RX_TIMEOUT_S + avr_board.HOST_LOST_S) + 1.0)
        with RawLine(board.port) as line:
            status = fr.parse_status_ok(line.ask(3, fr.STATUS).payload)
        steps = len(read_pulses(board.edges_path)[avr_board.PROJECTOR_PIN])
    assert status["state"] == "IDLE" and status["shown_pattern"] is None and status["error_flags"] & 0x80
    assert steps == 3 + 2  # dark -> 0 -> 1 -> 2, then 2 -> 3 -> dark when the host was given up


@pytest.fixture(scope="module")
def world(data_dir):
    from facescan.sim.world import SimWorld

    world = SimWorld(resolution=(160, 120), projector=PROJECTOR, spp=1)
    world.place(11)
    return world


def test_scan_through_the_board_reconstructs_like_the_emulated_one(world, tmp_path, avr_build):
    """`--rig serial:PTY --camera sim:SPOOL` against the simulated board, and the emulated rig: equal frames, equal
    surface."""
    from facescan.sim.rigs import EmulatedSerialRig
    from facescan.sim.world import FirmwareCamera
    from facescan.acquisition.cameras import FrameSpool
    from facescan.station.rigs import open_rig

    spec = default_spec(*PROJECTOR)
    emulated = EmulatedSerialRig(world, reply_timeout=3.0)
    try:
        expected = emulated.capture(spec)
    finally:
        emulated.close()

    calib = tmp_path / "rig.yaml"
    save_calibration(world.calibration, calib)
    spool = tmp_path / "spool"
    with AvrBoard(PROJECTOR) as board:
        feeder = SpoolFeeder(BoardObserver(board.edges_path, board.uart_path),
                             FirmwareCamera(world, FrameSpool(spool))).start()
        try:
            rig, _ = open_rig(f"serial:{board.port}", camera=f"sim:{spool}", calib=str(calib))
            try:
                capture = rig.capture(spec)
            finally:
                rig.close()
        finally:
            feeder.stop()
        exposures = read_pulses(board.edges_path)[avr_board.CAMERA_PIN]
    assert capture.meta["firmware"] == "facescan-avr" and len(exposures) == spec.n_frames
    assert exposure_timing(exposures, 20000)["error_max_us"] == pytest.approx(0.0, abs=0.1)
    np.testing.assert_array_equal(capture.frames, expected.frames)
    capture.ground_truth = expected.ground_truth = world.ground_truth()
    surface, report = reconstruct(capture)
    expected_surface, expected_report = reconstruct(expected)
    np.testing.assert_array_equal(surface.vertices, expected_surface.vertices)
    np.testing.assert_array_equal(surface.faces, expected_surface.faces)
    assert report["median_error_mm"] == expected_report["median_error_mm"] < 1.0


def test_avr_serial_rig_scans_the_subject(world):
    from facescan.acquisition.capture import check_frames
    from facescan.sim.rigs import AvrSerialRig

    rig = AvrSerialRig(world, reply_timeout=3.0)
    try:
        capture = rig.capture(default_spec(*PROJECTOR))
        status = rig.status()
    finally:
        rig.close()
    check_frames(capture.frames, capture.spec)  # complete, in order, complementary pairs
    assert status["firmware"] == "facescan-avr" and rig.name.startswith("avr:")
