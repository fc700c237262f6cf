"""The rig commands end to end: `facescan sim firmware` in its own process, `facescan rig probe` over its pty."""

import json
import subprocess
import sys

from facescan.station.cli import main


def test_probe_a_firmware_process_over_its_pty(capsys):
    firmware = subprocess.Popen([sys.executable, "-m", "facescan", "sim", "firmware", "--seconds", "20"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = firmware.stdout.readline().strip()
        assert port.startswith("/dev/pts/")
        assert main(["rig", "probe", "--port", port, "--json", "--timeout", "0.5"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["firmware"] == "facescan-emu" and info["projector_width"] == 1024
    finally:
        firmware.terminate()
        firmware.wait(timeout=10)


def test_probe_of_a_dead_port_fails_with_status_2(capsys):
    assert main(["rig", "probe", "--port", "/dev/facescan-no-such-port"]) == 2
    assert "cannot open rig port" in capsys.readouterr().err


def test_bad_fault_option_is_a_clear_error(capsys):
    assert main(["sim", "firmware", "--faults", "lightning=1", "--seconds", "0.1"]) == 2
    assert "unknown fault" in capsys.readouterr().err


def test_probe_the_firmware_on_the_simulated_board_over_its_pty(capsys):
    board = subprocess.Popen([sys.executable, "-m", "facescan", "sim", "firmware", "--avr", "--no-camera",
                              "--seconds", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = board.stdout.readline().strip()
        assert port.startswith("/dev/pts/"), board.stderr.read()
        assert main(["rig", "probe", "--port", port, "--json", "--timeout", "1.0"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["firmware"] == "facescan-avr" and info["state"] == "IDLE"
        assert (info["projector_width"], info["projector_height"]) == (1024, 768)
    finally:
        board.terminate()
        board.wait(timeout=10)


def test_faults_are_refused_for_the_simulated_board(capsys):
    assert main(["sim", "firmware", "--avr", "--faults", "drop=0.1", "--seconds", "1"]) == 2
    assert "--faults" in capsys.readouterr().err


def scan_and_reconstruct(rig, resolution, projector, tmp_path, capsys) -> dict:
    """`facescan scan` of simulated subject 3 with `rig`, then `facescan reconstruct --json`: the report."""
    capture = tmp_path / "capture"
    assert main(["scan", "--rig", rig, "--resolution", resolution, "--projector", projector, "--spp", "1",
                 "--subject-seed", "3", "--out", str(capture)]) == 0
    capsys.readouterr()
    assert main(["reconstruct", str(capture), "--out", str(tmp_path / "scan.ply"), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_scan_through_the_simulated_board_writes_a_capture_that_reconstructs(tmp_path, capsys):
    report = scan_and_reconstruct("avr", "320x240", "512x384", tmp_path, capsys)
    assert report["lit_valid_fraction"] > 0.9
    assert report["median_error_mm"] < 0.5  # the capture carries its ground truth


def test_display_latency_options_are_checked_before_a_rig_opens(capsys):
    assert main(["scan", "--rig", "hdmi:0@:999", "--display-latency", "nan", "--out", "x"]) == 2
    assert "--display-latency" in capsys.readouterr().err
    assert main(["rig", "latency", "--rig", "serial:/dev/null", "--camera", "opencv:0", "--step", "0"]) == 2
    assert "--step" in capsys.readouterr().err


def test_a_small_capture_whose_face_sees_part_of_the_projector_reconstructs(tmp_path, capsys):
    """A coarse Gray pattern dark over all the face sees equals the black frame there: no duplicate-frame alarm."""
    assert scan_and_reconstruct("sim", "160x120", "256x192", tmp_path, capsys)["lit_valid_fraction"] > 0.9
