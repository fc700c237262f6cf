"""The serial rig against the emulated firmware over a real pseudo-terminal, with every injected fault."""

import time

import pytest

from facescan.acquisition.serial_rig import RigError, SerialRig, probe
from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState


def run_sequence(rig, count=6):
    rig.hello()
    rig.load(count, {"kind": "test"})
    counters = []
    for k in range(count):
        rig.show(k)
        counters.append(rig.trigger(1000))
    return counters


def test_clean_line_runs_a_sequence_and_exposes_each_shown_pattern():
    exposed = []
    state = FirmwareState(on_expose=lambda spec, pattern, counter: exposed.append((pattern, counter)))
    with FirmwareServer(state) as fw, SerialRig(fw.port, reply_timeout=0.5) as rig:
        assert run_sequence(rig) == [1, 2, 3, 4, 5, 6]
        assert rig.info["firmware"] == "facescan-emu" and rig.info["projector_width"] == 1024
        assert rig.status()["frame_counter"] == 6
        rig.abort()
        assert rig.status()["shown_pattern"] is None
    assert exposed == [(k, k) for k in range(6)]
    assert rig.stats["retries"] == 0


def test_probe_reports_firmware_and_status():
    with FirmwareServer() as fw:
        info = probe(fw.port, reply_timeout=0.5)
    assert info["firmware"] == "facescan-emu" and info["state"] == "IDLE"


@pytest.mark.parametrize("fault", ["garbage=0.5", "drop=0.3", "duplicate=0.5", "bad_crc=0.3", "out_of_sequence=0.3"])
def test_line_faults_recover_within_bounded_retries(fault):
    exposed = []
    state = FirmwareState(on_expose=lambda spec, pattern, counter: exposed.append(pattern))
    plan = FaultPlan.parse(fault + ",seed=3")
    with FirmwareServer(state, plan) as fw, SerialRig(fw.port, reply_timeout=0.3, retries=6) as rig:
        run_sequence(rig)
    # Resends are idempotent: every pattern exposed exactly once, in order, however the line behaves.
    assert exposed == list(range(6))


def test_stall_longer_than_the_budget_fails_clearly_and_in_bounded_time():
    plan = FaultPlan(stall_s=2.0, stall_at=2)
    with FirmwareServer(faults=plan) as fw, SerialRig(fw.port, reply_timeout=0.2, retries=2) as rig:
        rig.hello()
        start = time.monotonic()
        with pytest.raises(RigError, match="no valid reply to LOAD"):
            rig.load(4, {})
        assert time.monotonic() - start < 1.5  # (retries + 1) x timeout, not the stall


def test_disconnect_mid_sequence_is_a_clear_error():
    plan = FaultPlan(disconnect_at=5)
    with FirmwareServer(faults=plan) as fw, SerialRig(fw.port, reply_timeout=0.2, retries=1) as rig:
        with pytest.raises(RigError, match="disconnected|no valid reply"):
            run_sequence(rig)


def test_wrong_firmware_version_is_refused():
    with FirmwareServer(faults=FaultPlan(protocol_version=7)) as fw, SerialRig(fw.port, reply_timeout=0.3) as rig:
        with pytest.raises(RigError, match="protocol 7"):
            rig.hello()


def test_show_before_load_is_refused_with_the_firmware_reason():
    with FirmwareServer() as fw, SerialRig(fw.port, reply_timeout=0.3) as rig:
        rig.hello()
        with pytest.raises(RigError, match="NOT_LOADED"):
            rig.show(0)


def test_resent_command_is_not_executed_twice():
    from facescan.acquisition import framing as fr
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
