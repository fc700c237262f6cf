"""The `facescan sim` commands: simulated datasets, scans, calibration targets and the emulated rig firmware.

    facescan sim dataset      --subjects N --out DIR [--twins K] [--expressions E] [--resolution WxH]
    facescan sim scan         --subject-seed S --out CAPTURE_DIR [--expression NAME[=W]] [--pose Y,P,R] ...
    facescan sim calib-target --out DIR [--poses N] [--board SPEC] [--resolution WxH] [--projector WxH]
    facescan sim firmware     [--resolution WxH] [--projector WxH] [--faults SPEC] [--seconds T]

`sim firmware` prints the pty's device path on its first line (so scripts can
read it), writes the rig's exact calibration where `--calib-out` says, and puts
every exposed frame in the `--spool` folder, where `facescan scan --rig
serial:PORT --camera sim:SPOOL` reads it. The subject in view is fixed for the run.
"""

from __future__ import annotations

import json
import signal
import sys
import tempfile
import time

from facescan.errors import FacescanError
from facescan.station.commands.arguments import check_seed, parse_size
from facescan.station.commands.outputs import check_output_dir, check_output_file, clean_partials


def register(tree) -> None:
    """Add `sim dataset`, `sim scan`, `sim calib-target` and `sim firmware` to the command tree."""
    _register_dataset(tree)
    _register_scan(tree)
    _register_calib_target(tree)
    _register_firmware(tree)


# ----------------------------------------------------------------------------- sim dataset
def _register_dataset(tree) -> None:
    parser = tree.add("dataset", group="sim", help="write a database of simulated face scans (PLY + manifest.json)")
    parser.add_argument("--subjects", type=int, required=True, help="number of subjects, twins included")
    parser.add_argument("--twins", type=int, default=0, help="twin pairs: the last K subjects are twins of the first K")
    parser.add_argument("--expressions", type=int, default=26,
                        help="probe expressions per subject from the standard set (0..26), neutral added")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole dataset (default 0)")
    parser.add_argument("--out", required=True, help="output folder (new or empty; see --force)")
    parser.add_argument("--albedo", choices=("subject", "shared"), default="subject",
                        help="per-subject albedo, or one albedo shared by all (texture results without identity cues)")
    parser.add_argument("--resolution", default="640x480", help="camera WxH, same field of view (default 640x480)")
    parser.add_argument("--force", action="store_true", help="replace the scans and manifest in a non-empty --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_dataset)


def _dataset(args) -> int:
    width, height = parse_size(args.resolution, "--resolution")
    seed = check_seed(args.seed, "--seed")
    check_output_dir(args.out, "--out")

    from facescan.sim.dataset import check_counts, generate_dataset
    from facescan.sim.range_scanner import ScannerConfig

    check_counts(args.subjects, args.twins, args.expressions)
    config = ScannerConfig().with_resolution(width, height)
    start = time.perf_counter()
    manifest = generate_dataset(args.out, subjects=args.subjects, twins=args.twins, expressions=args.expressions,
                                seed=seed, albedo=args.albedo, config=config, force=args.force,
                                progress=not args.quiet)
    seconds = time.perf_counter() - start
    n = len(manifest["scans"])
    print(f"wrote {n} scans ({args.subjects} subjects, {args.twins} twin pair{'' if args.twins == 1 else 's'}, "
          f"{manifest['n_expressions']} "
          f"expressions incl. neutral, albedo {args.albedo}) to {args.out} in {seconds:.1f} s "
          f"({seconds / n:.2f} s per scan)")
    return 0


# ----------------------------------------------------------------------------- sim scan
def _register_scan(tree) -> None:
    p = tree.add("scan", group="sim", help="scan a simulated subject with the Mitsuba-rendered coded-light rig")
    p.add_argument("--subject-seed", type=int, required=True, metavar="S", help="identity seed of the subject")
    p.add_argument("--expression", action="append", default=[], metavar="NAME[=W]",
                   help="blendshape weight NAME=W (repeatable), or a standard expression name such as smile_mild "
                        "or jaw_open_full (NAME=W entries then adjust it)")
    p.add_argument("--resolution", default="640x480", metavar="WxH", help="camera resolution (default 640x480)")
    p.add_argument("--projector", default="1024x768", metavar="WxH", help="projector resolution (default 1024x768)")
    p.add_argument("--spp", type=int, default=4, metavar="N", help="samples per pixel: 1, 4, 16, 64 or 256 (default 4)")
    p.add_argument("--seed", type=int, default=0, help="render and sensor-noise seed (default 0)")
    p.add_argument("--ambient", type=float, default=None, metavar="A",
                   help="ambient light level, fraction of the projector's white (default 0.03)")
    p.add_argument("--distance", type=float, default=None, metavar="MM", help="camera to nose tip, mm (default 640)")
    p.add_argument("--pose", default="0,0,0", metavar="YAW,PITCH,ROLL", help="head rotation, degrees")
    p.add_argument("--albedo", choices=("subject", "shared"), default="subject",
                   help="the subject's own skin texture, or one texture shared by all subjects")
    p.add_argument("--skin", choices=("diffuse", "glossy"), default="diffuse", help="skin reflectance model")
    p.add_argument("--bit-depth", type=int, default=10, metavar="B", help="camera ADC bits, 8-16 (default 10)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing capture directory")
    p.add_argument("--json", action="store_true", help="print the capture's metadata as JSON")
    p.add_argument("--out", required=True, metavar="CAPTURE_DIR", help="capture directory to write")
    p.set_defaults(func=_scan)


def parse_expression(items: list[str]):
    """None, a standard expression name, or a weights dict, from repeated --expression values."""
    names = [item for item in items if "=" not in item]
    pairs = [item for item in items if "=" in item]
    if len(names) > 1:
        raise FacescanError(f"give at most one standard expression name, got {', '.join(names)}")
    weights = {}
    if names:
        from facescan.sim.face_model import FaceModel
        from facescan.sim.mitsuba_rig import resolve_expression

        weights.update(resolve_expression(FaceModel.load(), names[0])[1])
    for item in pairs:
        name, _, value = item.partition("=")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            raise FacescanError(f"--expression {item!r}: the weight must be a number in [0, 1], e.g. jawOpen=0.6") from None
    if names and not pairs:
        return names[0]
    return weights or None


def parse_pose(text: str) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees from --pose 'YAW,PITCH,ROLL', each within +-60."""
    parts = str(text).split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or any(abs(v) > 60 for v in values):
        raise FacescanError(f"--pose must be YAW,PITCH,ROLL in degrees (each within +-60), got {text!r}")
    return values


def _scan(args) -> int:
    resolution = parse_size(args.resolution, "--resolution")
    projector = parse_size(args.projector, "--projector")
    subject_seed = check_seed(args.subject_seed, "--subject-seed")
    seed = check_seed(args.seed, "--seed")
    pose = parse_pose(args.pose)
    expression = parse_expression(args.expression)
    check_output_dir(args.out, "--out", must_be_empty=not args.overwrite)
    clean_partials(args.out)

    from facescan.acquisition.patterns import default_spec
    from facescan.sim.camera_model import CameraModel
    from facescan.sim.mitsuba_rig import (DEFAULT_AMBIENT, DEFAULT_DISTANCE_MM, RigGeometry, SimulatedRig,
                                          scan_subject)

    camera = CameraModel(bit_depth=args.bit_depth)
    rig = SimulatedRig(RigGeometry(camera_size=resolution, projector_size=projector), spp=args.spp, skin=args.skin)
    t0 = time.perf_counter()
    spec = default_spec(*projector)
    progress = _FrameProgress(spec.n_frames)
    try:
        out = scan_subject(args.out, subject_seed=subject_seed, expression=expression, resolution=resolution,
                           projector=projector, spp=args.spp, seed=seed, patterns=spec, camera=camera,
                           ambient=DEFAULT_AMBIENT if args.ambient is None else args.ambient,
                           distance_mm=DEFAULT_DISTANCE_MM if args.distance is None else args.distance,
                           pose_deg=pose, albedo=args.albedo, rig=rig, overwrite=args.overwrite,
                           progress=progress)
    finally:
        progress.close()
    seconds = time.perf_counter() - t0
    doc = json.loads((out / "capture.json").read_text())
    if args.json:
        print(json.dumps({"capture": str(out), "frames": len(doc["frames"]), "seconds": seconds,
                          "meta": doc["meta"]}, indent=1))
    else:
        subject = doc["meta"]["subject"]
        print(f"wrote {out}: {len(doc['frames'])} frames {resolution[0]}x{resolution[1]}, subject "
              f"{subject['subject_seed']} ({subject['expression']}), {seconds:.1f} s")
    return 0


class _FrameProgress:
    """A tqdm bar on stderr over the frames rendered (silent when stderr is not a terminal)."""

    def __init__(self, total: int):
        from tqdm import tqdm

        self._bar = tqdm(total=total, unit="frame", desc="render", file=sys.stderr, disable=not sys.stderr.isatty())
        self._done = 0

    def __call__(self, done: int):
        self._bar.update(done - self._done)
        self._done = done

    def close(self):
        self._bar.close()


# ----------------------------------------------------------------------------- sim calib-target
def _register_calib_target(tree) -> None:
    p = tree.add("calib-target", group="sim",
                 help="render a calibration board in N poses with the Mitsuba rig, as capture directories plus the "
                      "rig's true calibration")
    p.add_argument("--poses", type=int, default=12, help="number of board poses (default 12, the measured set; 6 or more)")
    p.add_argument("--out", required=True, help="folder to create (pose_NN/ captures, true_calibration.yaml)")
    # The default board is named in the command's output, not here: its module loads the renderer (slow for --help).
    p.add_argument("--board", default=None,
                   help="printed board (default: the simulated target's standard ChArUco board, named in the output)")
    p.add_argument("--resolution", default="640x480", help="camera WxH (default 640x480)")
    p.add_argument("--projector", default="1024x768", help="projector WxH (default 1024x768)")
    p.add_argument("--spp", type=int, default=16, help="samples per camera pixel (default 16)")
    p.add_argument("--seed", type=int, default=0, help="render, pose jitter and noise seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=_calib_target)


def _calib_target(args) -> int:
    resolution = parse_size(args.resolution, "--resolution")
    projector = parse_size(args.projector, "--projector")
    seed = check_seed(args.seed, "--seed")
    check_output_dir(args.out, "--out", must_be_empty=not args.overwrite)
    clean_partials(args.out)

    from facescan.sim.calibration_target import DEFAULT_BOARD, render_target

    bar = None
    if not args.json:
        from tqdm import tqdm
        bar = tqdm(total=args.poses, desc="rendering board poses", unit="pose")

    def progress(done, total):
        if bar is not None:
            bar.update(1)

    try:
        out = render_target(args.out, n_poses=args.poses, board=args.board or DEFAULT_BOARD, resolution=resolution,
                            projector=projector, spp=args.spp, seed=seed, overwrite=args.overwrite,
                            progress=progress)
    finally:
        if bar is not None:
            bar.close()
    doc = json.loads((out / "target.json").read_text())
    if args.json:
        print(json.dumps({"out": str(out), "captures": doc["captures"], "truth": doc["truth"],
                          "board": doc["board"]}, indent=1))
    else:
        print(f"wrote {len(doc['captures'])} board captures to {out} (truth: {out / doc['truth']}); calibrate with\n"
              f"  facescan calibrate {out}/pose_* --board {doc['board']} --projector {projector[0]}x{projector[1]} "
              f"--out calib.yaml")
    return 0


# ----------------------------------------------------------------------------- sim firmware
def _register_firmware(tree) -> None:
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
    parser.add_argument("--avr", action="store_true",
                        help="run the controller firmware (firmware/) on a simulated ATmega328P instead of the Python "
                        "emulation; faults are then the line's, not the device's (--faults is refused)")
    parser.set_defaults(func=_firmware)


def _firmware(args) -> int:
    resolution = parse_size(args.resolution, "--resolution")
    width, height = parse_size(args.projector, "--projector")
    subject_seed = check_seed(args.subject_seed, "--subject-seed")
    if args.spool:
        check_output_dir(args.spool, "--spool")
    if args.calib_out:
        check_output_file(args.calib_out, "--calib-out")
        clean_partials(args.calib_out)

    from facescan.acquisition.rig import FrameSpool
    from facescan.calibration.model import save_calibration
    from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState

    if args.avr and args.faults:
        raise FacescanError("--faults injects faults into the Python emulation; the simulated board runs the firmware "
                            "unchanged: drop --faults (or --avr)")
    try:
        faults = FaultPlan.parse(args.faults)
    except ValueError as error:
        raise FacescanError(f"bad firmware option: {error}") from None
    spool_dir = args.spool or tempfile.mkdtemp(prefix="facescan-spool-")
    camera = None
    if not args.no_camera:
        from facescan.sim.world import FirmwareCamera, SimWorld

        world = SimWorld(resolution=resolution, projector=(width, height), spp=args.spp)
        world.place(subject_seed, expression=args.expression)
        camera = FirmwareCamera(world, FrameSpool(spool_dir))
        if args.calib_out:
            save_calibration(world.calibration, args.calib_out)
    if args.avr:
        return _serve_simulated_board((width, height), camera, spool_dir, args.seconds)
    state = FirmwareState(projector_width=width, projector_height=height, on_expose=camera)
    server = FirmwareServer(state, faults).start()
    print(server.port, flush=True)
    seen = "no camera" if args.no_camera else f"camera frames in {spool_dir}"
    print(f"facescan-emu speaking protocol 1 on {server.port}, {seen} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        _wait(args.seconds)
    finally:
        server.stop()
    return 0


def _serve_simulated_board(projector, camera, spool_dir, seconds: float) -> int:
    """The firmware on simavr behind a pty; with a camera, each exposure the board times is rendered into the spool."""
    from facescan.sim.avr_board import AvrBoard, BoardObserver, SpoolFeeder

    board = AvrBoard(projector)
    feeder = None
    signal.signal(signal.SIGTERM, _exit_quietly)  # how scripts stop a server: the board is then stopped below
    try:
        if camera is not None:
            feeder = SpoolFeeder(BoardObserver(board.edges_path, board.uart_path), camera).start()
        print(board.port, flush=True)
        seen = "no camera" if camera is None else f"camera frames in {spool_dir}"
        print(f"controller firmware on a simulated ATmega328P at {board.port}, {seen} (Ctrl-C to stop)",
              file=sys.stderr, flush=True)
        _wait(seconds)
    finally:
        if feeder is not None:
            feeder.stop()
        board.stop()
    return 0


def _exit_quietly(signum, frame) -> None:
    raise SystemExit(0)


def _wait(seconds: float) -> None:
    """Sleep for `seconds` (0: until Ctrl-C)."""
    deadline = time.monotonic() + seconds if seconds else None
    while deadline is None or time.monotonic() < deadline:
        time.sleep(0.1)
