"""The serial rig over a real pseudo-terminal against both devices (the Python emulation and the firmware on simavr),
with faults injected on the line, and the emulation's own reply faults."""

import json
import time

import pytest

from facescan.acquisition import framing as fr
from facescan.acquisition.serial_rig import RigError, SerialRig, probe
from facescan.sim.avr_board import CableFaults, FaultyCable, write_raw
from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState
from rig_devices import RawLine, nak_code


def run_sequence(rig, count=6):
    rig.hello()
    rig.load(count, {"kind": "test"})
    counters = []
    for k in range(count):
        rig.show(k)
        counters.append(rig.trigger(1000))
    return counters


def test_clean_line_runs_a_sequence_and_exposes_each_shown_pattern(device):
    with SerialRig(device.port, reply_timeout=0.5) as rig:
        assert run_sequence(rig) == [1, 2, 3, 4, 5, 6]
        assert rig.info["firmware"] == device.firmware and rig.info["projector_width"] == 1024
        assert rig.status()["frame_counter"] == 6
        rig.abort()
        status = rig.status()
    assert status["shown_pattern"] is None and status["state"] == "IDLE"
    assert device.exposed() == list(range(6))
    assert rig.stats["retries"] == 0


def test_probe_reports_firmware_and_status(device):
    info = probe(device.port, reply_timeout=0.5)
    assert info["firmware"] == device.firmware and info["state"] == "IDLE"


@pytest.mark.parametrize("fault", ["garbage=0.5", "bad_crc=0.3", "truncate=0.3", "drop=0.3", "reply_drop=0.3",
                                   "reply_garbage=0.5", "reply_bad_crc=0.3", "reply_duplicate=0.5"])
def test_line_faults_recover_within_bounded_retries(device, fault):
    with FaultyCable(device.port, CableFaults.parse(fault + ",seed=1")) as cable, \
            SerialRig(cable.port, reply_timeout=0.3, retries=6) as rig:
        run_sequence(rig)
    assert sum(cable.counts.values()) > 0  # the fault did happen
    # Resends are idempotent: every pattern exposed exactly once, in order, however the line behaves.
    assert device.exposed() == list(range(6))


@pytest.mark.parametrize("fault", ["garbage=0.5", "drop=0.3", "duplicate=0.5", "bad_crc=0.3", "out_of_sequence=0.3"])
def test_emulated_firmware_reply_faults_recover(fault):
    exposed = []
    state = FirmwareState(on_expose=lambda spec, pattern, counter: exposed.append(pattern))
    plan = FaultPlan.parse(fault + ",seed=3")
    with FirmwareServer(state, plan) as fw, SerialRig(fw.port, reply_timeout=0.3, retries=6) as rig:
        run_sequence(rig)
    assert exposed == list(range(6))


def test_stall_longer_than_the_budget_fails_clearly_and_in_bounded_time():
    plan = FaultPlan(stall_s=2.0, stall_at=2)
    with FirmwareServer(faults=plan) as fw, SerialRig(fw.port, reply_timeout=0.2, retries=2) as rig:
        rig.hello()
        start = time.monotonic()
        with pytest.raises(RigError, match="no valid reply to LOAD"):
            rig.load(4, {})
        assert time.monotonic() - start < 1.5  # (retries + 1) x timeout, not the stall


def test_lost_line_is_a_clear_error_in_bounded_time(device):
    """Every command lost on the way (a cut wire): the host gives up after its retries, naming the command."""
    with FaultyCable(device.port, CableFaults(drop=1.0)) as cable, \
            SerialRig(cable.port, reply_timeout=0.2, retries=2) as rig:
        start = time.monotonic()
        with pytest.raises(RigError, match="no valid reply to HELLO"):
            rig.hello()
        assert time.monotonic() - start < 1.5


def test_device_gone_mid_sequence_is_a_clear_error(device):
    with SerialRig(device.port, reply_timeout=0.2, retries=1) as rig:
        rig.hello()
        rig.load(4, {})
        rig.show(0)
        device.vanish()
        with pytest.raises(RigError, match="disconnected|no valid reply"):
            rig.trigger(1000)


def test_emulated_disconnect_mid_sequence_is_a_clear_error():
    plan = FaultPlan(disconnect_at=5)
    with FirmwareServer(faults=plan) as fw, SerialRig(fw.port, reply_timeout=0.2, retries=1) as rig:
        with pytest.raises(RigError, match="disconnected|no valid reply"):
            run_sequence(rig)


def test_host_vanishing_mid_frame_leaves_the_device_usable(device):
    """Half a frame, then the host is gone; the next host's commands are answered after their first retry at most."""
    write_raw(device.port, fr.encode_frame(fr.Frame(9, fr.SHOW, fr.show_payload(1)))[:5])
    with SerialRig(device.port, reply_timeout=0.3, retries=3) as rig:
        assert run_sequence(rig, count=3) == [1, 2, 3]
        assert rig.stats["retries"] <= 1
    assert device.exposed() == [0, 1, 2]


def test_wrong_firmware_version_is_refused():
    with FirmwareServer(faults=FaultPlan(protocol_version=7)) as fw, SerialRig(fw.port, reply_timeout=0.3) as rig:
        with pytest.raises(RigError, match="protocol 7"):
            rig.hello()


def test_host_of_another_protocol_version_is_refused(device):
    with RawLine(device.port) as line:
        assert nak_code(line.ask(0, fr.HELLO, fr.hello_payload(2))) == "VERSION_MISMATCH"
        assert nak_code(line.ask(1, 0x42, b"xyz")) == "UNKNOWN_COMMAND"


def test_show_before_load_is_refused_with_the_firmware_reason(device):
    with SerialRig(device.port, reply_timeout=0.3) as rig:
        rig.hello()
        with pytest.raises(RigError, match="NOT_LOADED"):
            rig.show(0)
        with pytest.raises(RigError, match="NOT_LOADED"):
            rig.trigger(1000)


def test_abort_returns_to_idle_and_forgets_the_set(device):
    """PROTOCOL.md: ABORT blanks the projector and returns to IDLE."""
    with SerialRig(device.port, reply_timeout=0.3) as rig:
        rig.hello()
        rig.load(3, {})
        rig.show(1)
        rig.abort()
        assert rig.status() == {"state": "IDLE", "shown_pattern": None, "frame_counter": 0,
                                "error_flags": rig.status()["error_flags"]}
        with pytest.raises(RigError, match="NOT_LOADED"):
            rig.show(0)


def test_trigger_returns_to_the_state_it_started_in(device):
    with SerialRig(device.port, reply_timeout=0.3) as rig:
        rig.hello()
        rig.load(3, {})
        rig.trigger(500)
        assert rig.status()["state"] == "LOADED"
        rig.show(2)
        rig.trigger(500)
        assert rig.status()["state"] == "SHOWING"


@pytest.mark.parametrize("code, payload", [
    (fr.STATUS, b"\x00"),
    (fr.ABORT, b"\x00"),
    (fr.SHOW, b"\x01"),
    (fr.TRIGGER, fr.trigger_payload(0)),
    (fr.LOAD, fr.load_payload(0, "{}")),
    (fr.LOAD, fr.load_payload(4, "[1, 2]")),
    (fr.LOAD, fr.load_payload(4, '{"n_frames": 4,')),
    (fr.LOAD, fr.load_payload(4, '{"n_frames": 5}')),
    (fr.LOAD, fr.load_payload(4, '{"projector_width": 800, "projector_height": 600}')),
    (fr.LOAD, fr.load_payload(4, '{"gain": NaN}')),
], ids=["status-payload", "abort-payload", "short-show", "zero-exposure", "empty-set", "not-an-object",
        "truncated-json", "count-disagrees", "other-projector", "nan"])
def test_payloads_the_document_refuses_get_bad_payload(device, code, payload):
    with RawLine(device.port) as line:
        line.ask(0, fr.LOAD, fr.load_payload(4, json.dumps({"n_frames": 4})))
        assert nak_code(line.ask(1, code, payload)) == "BAD_PAYLOAD"


def test_resent_trigger_gets_the_same_ack_and_exposes_once(device):
    with RawLine(device.port) as line:
        assert nak_code(line.ask(0, fr.LOAD, fr.load_payload(2, "{}"))) == "ACK"
        assert nak_code(line.ask(1, fr.SHOW, fr.show_payload(0))) == "ACK"
        first = line.ask(2, fr.TRIGGER, fr.trigger_payload(2000))
        again = line.ask(2, fr.TRIGGER, fr.trigger_payload(2000))  # its ACK "lost": the host resends
        assert first is not None and first == again and fr.parse_ack(first.payload) == 1
        assert fr.parse_ack(line.ask(3, fr.TRIGGER, fr.trigger_payload(2000)).payload) == 2  # a new SEQ: a new frame
    assert device.exposed() == [0, 0]


def test_resent_command_is_not_executed_twice():
    state = FirmwareState()
    state.handle(fr.Frame(0, fr.LOAD, fr.load_payload(2, "{}")))
    trigger = fr.Frame(1, fr.TRIGGER, fr.trigger_payload(100))
    first, again = state.handle(trigger), state.handle(trigger)
    assert first == again and state.frame_counter == 1
    state.handle(fr.Frame(2, fr.TRIGGER, fr.trigger_payload(100)))  # a new SEQ is a new exposure
    assert state.frame_counter == 2


def test_missing_port_is_a_clear_error():
    with pytest.raises(RigError, match="cannot open rig port"):
        SerialRig("/dev/does-not-exist")


def test_unknown_fault_name_is_refused():
    with pytest.raises(ValueError, match="unknown fault"):
        FaultPlan.parse("lightning=1")
    with pytest.raises(ValueError, match="unknown cable fault"):
        CableFaults.parse("lightning=1")
