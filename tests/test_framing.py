"""The serial protocol's framing: the exchanges replayed from acquisition/PROTOCOL.md, and resynchronisation."""

import re
from pathlib import Path

import pytest

from facescan.acquisition import framing as fr

PROTOCOL = Path(fr.__file__).with_name("PROTOCOL.md").read_text()


def documented_exchanges():
    """Every `host:`/`device:` hex line of the protocol document, in order."""
    return [(side, bytes.fromhex(hexes)) for side, hexes in re.findall(r"- (host|device):\s+`([0-9a-f ]+)`", PROTOCOL)]


def test_crc_check_value():
    assert fr.crc16_ccitt(b"123456789") == 0x29B1


def test_document_has_the_exchanges():
    assert len(documented_exchanges()) == 5


def test_replayed_exchanges_decode_to_what_the_document_says():
    expected = [
        fr.Frame(0, fr.HELLO, fr.hello_payload(1)),
        fr.Frame(0, fr.HELLO_OK, fr.hello_ok_payload(1, 1024, 768, "facescan-emu")),
        fr.Frame(1, fr.SHOW, fr.show_payload(3)),
        fr.Frame(1, fr.ACK, fr.ack_payload(0)),
        fr.Frame(1, fr.NAK, fr.nak_payload(4, "no pattern set loaded")),
    ]
    used = 0
    for (side, wire), frame in zip(documented_exchanges(), expected):
        assert fr.encode_frame(frame) == wire, f"{side} bytes for {frame.name} differ from the document"
        assert fr.FrameDecoder().feed(wire) == [frame]
        used += 1
    assert used == len(expected)  # no documented exchange goes unused
    assert fr.parse_hello_ok(expected[1].payload)["firmware"] == "facescan-emu"
    assert fr.parse_nak(expected[4].payload) == (4, "no pattern set loaded")


def test_decoder_resynchronises_after_garbage_and_bad_crc():
    good = [fr.Frame(i, fr.ACK, fr.ack_payload(i)) for i in range(3)]
    corrupted = bytearray(fr.encode_frame(fr.Frame(9, fr.ACK, fr.ack_payload(9))))
    corrupted[6] ^= 0xFF  # a flipped payload byte: the CRC must catch it
    stream = (b"\x00\xa5\xa5garbage" + fr.encode_frame(good[0]) + bytes(corrupted)
              + b"\xa5\xff\xff" + fr.encode_frame(good[1]) + fr.encode_frame(good[2]))
    decoder = fr.FrameDecoder()
    frames = []
    for i in range(0, len(stream), 3):  # bytes arrive in arbitrary chunks
        frames += decoder.feed(stream[i:i + 3])
    # The stray "a5 ff ff" announces a 421-byte payload: its bytes hold the last frames back
    # until the line goes idle, when the decoder gives up on it and finds them.
    assert frames == good[:1]
    frames += decoder.idle()
    assert frames == good
    assert decoder.crc_errors >= 1 and decoder.garbage_bytes > 0 and decoder.pending == 0


def test_partial_frame_waits_for_the_rest():
    wire = fr.encode_frame(fr.Frame(5, fr.SHOW, fr.show_payload(7)))
    decoder = fr.FrameDecoder()
    assert decoder.feed(wire[:4]) == []
    assert decoder.feed(wire[4:]) == [fr.Frame(5, fr.SHOW, fr.show_payload(7))]


def test_oversized_payload_is_refused():
    with pytest.raises(ValueError, match="exceeds"):
        fr.encode_frame(fr.Frame(0, fr.LOAD, bytes(fr.MAX_PAYLOAD + 1)))


def test_status_payload_round_trip():
    status = fr.parse_status_ok(fr.status_ok_payload(2, 5, 41, 0))
    assert status == {"state": "SHOWING", "shown_pattern": 5, "frame_counter": 41, "error_flags": 0}


def test_documented_exchanges_replay_on_each_device(device):
    """The host lines of PROTOCOL.md sent to a powered-up device get the device lines back, byte for byte (the
    firmware's own name in HELLO_OK; exchange 2 after a LOAD, exchange 3 before one)."""
    from rig_devices import RawLine

    (_, hello), (_, hello_ok), (_, show), (_, ack), (_, not_loaded) = documented_exchanges()
    with RawLine(device.port) as line:
        line.send(hello)
        reply = line.reply(0)
        documented = fr.FrameDecoder().feed(hello_ok)[0]
        assert reply.payload[:5] == documented.payload[:5] and fr.parse_hello_ok(reply.payload)["firmware"] == device.firmware
        line.send(show)
        assert fr.encode_frame(line.reply(1)) == not_loaded
        assert line.ask(2, fr.LOAD, fr.load_payload(4, '{"n_frames":4}')).code == fr.ACK
        line.send(show)
        assert fr.encode_frame(line.reply(1)) == ack
