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
