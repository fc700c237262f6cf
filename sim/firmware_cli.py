"""`facescan sim firmware`: the emulated rig controller on a real pseudo-terminal, until interrupted."""

from __future__ import annotations

import sys
import time


def register(tree):
    parser = tree.add("firmware", group="sim", help="emulated rig firmware on a pseudo-terminal (prints its device path)")
    parser.add_argument("--projector", default="1024x768", help="projector size WxH the firmware reports (default 1024x768)")
    parser.add_argument("--faults", default="", help="fault injection, e.g. 'garbage=0.1,drop=0.05,stall_s=3,stall_at=4' "
                        "(keys: garbage drop duplicate bad_crc out_of_sequence stall_s stall_at disconnect_at "
                        "protocol_version seed)")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (default: run until Ctrl-C)")
    parser.set_defaults(func=_run)


def _run(args) -> int:
    from facescan.errors import FacescanError
    from sim.firmware import FaultPlan, FirmwareServer, FirmwareState

    try:
        width, height = (int(v) for v in args.projector.lower().split("x"))
        faults = FaultPlan.parse(args.faults)
    except ValueError as error:
        raise FacescanError(f"bad firmware option: {error}") from None
    server = FirmwareServer(FirmwareState(projector_width=width, projector_height=height), faults).start()
    print(server.port, flush=True)
    print(f"facescan-emu speaking protocol 1 on {server.port} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        deadline = time.monotonic() + args.seconds if args.seconds else None
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        server.stop()
    return 0
