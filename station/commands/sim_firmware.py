"""`facescan sim firmware`: the emulated rig controller on a real pseudo-terminal, with a simulated camera behind it.

It prints the pty's device path on its first line (so scripts can read it),
writes the rig's exact calibration where `--calib-out` says, and puts every
exposed frame in the `--spool` folder, where `facescan scan --rig serial:PORT
--camera sim:SPOOL` reads it. The subject in view is fixed for the run.
"""

from __future__ import annotations

import sys
import tempfile
import time


def register(tree):
    parser = tree.add("firmware", group="sim", help="emulated rig firmware on a pseudo-terminal (prints its device path)")
    parser.add_argument("--resolution", default="640x480", help="simulated camera WxH (default 640x480)")
    parser.add_argument("--projector", default="1024x768", help="projector WxH (default 1024x768)")
    parser.add_argument("--subject-seed", type=int, default=0, help="simulated subject in view (default 0)")
    parser.add_argument("--expression", default=None, help="standard expression name (default neutral)")
    parser.add_argument("--spp", type=int, default=4, help="render samples per pixel (default 4)")
    parser.add_argument("--spool", default=None, help="folder for exposed frames (default: a new temporary folder)")
    parser.add_argument("--calib-out", default=None, help="write the rig's exact calibration (YAML) here")
    parser.add_argument("--no-camera", action="store_true", help="protocol only: no Mitsuba render on TRIGGER")
    parser.add_argument("--faults", default="", help="fault injection, e.g. 'garbage=0.1,drop=0.05,stall_s=3,stall_at=4' "
                        "(keys: garbage drop duplicate bad_crc out_of_sequence stall_s stall_at disconnect_at "
                        "protocol_version seed)")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (default: run until Ctrl-C)")
    parser.set_defaults(func=_run)


def parse_size(text: str, what: str) -> tuple[int, int]:
    from facescan.errors import FacescanError
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise FacescanError(f"{what} must be WIDTHxHEIGHT, e.g. 640x480; got {text!r}") from None
    return width, height


def _run(args) -> int:
    from facescan.acquisition.rig import FrameSpool
    from facescan.calibration.model import save_calibration
    from facescan.errors import FacescanError
    from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState

    width, height = parse_size(args.projector, "--projector")
    try:
        faults = FaultPlan.parse(args.faults)
    except ValueError as error:
        raise FacescanError(f"bad firmware option: {error}") from None
    state = FirmwareState(projector_width=width, projector_height=height)
    spool_dir = args.spool or tempfile.mkdtemp(prefix="facescan-spool-")
    if not args.no_camera:
        from facescan.sim.world import FirmwareCamera, SimWorld

        world = SimWorld(resolution=parse_size(args.resolution, "--resolution"), projector=(width, height), spp=args.spp)
        world.place(args.subject_seed, expression=args.expression)
        state.on_expose = FirmwareCamera(world, FrameSpool(spool_dir))
        if args.calib_out:
            save_calibration(world.calibration, args.calib_out)
    server = FirmwareServer(state, faults).start()
    print(server.port, flush=True)
    camera = "no camera" if args.no_camera else f"camera frames in {spool_dir}"
    print(f"facescan-emu speaking protocol 1 on {server.port}, {camera} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        deadline = time.monotonic() + args.seconds if args.seconds else None
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        server.stop()
    return 0
