"""The scanner commands: `scan`, `stream`, `console` with a rig (simulated, emulated, avr, serial or hdmi), `rig probe` and `rig latency`."""

from __future__ import annotations

import json
import math
import sys

from facescan.errors import FacescanError
from facescan.station.commands.arguments import check_seed, parse_names, parse_seeds, parse_size
from facescan.station.commands.outputs import check_output_dir, check_output_file, clean_partials


def _rig_options(parser, *, default="sim"):
    parser.add_argument("--rig", default=default,
                        help="sim (Mitsuba in process), emulated (the emulated firmware on a real pty, in process), "
                        "avr (the controller firmware on a simulated ATmega328P behind a pty), serial:PORT "
                        "(a hardware-triggered rig: controller + trigger-input camera) or hdmi:MONITOR[@XDISPLAY] "
                        f"(a software-synchronised rig: HDMI projector + free-running camera) (default {default})")
    parser.add_argument("--camera", default=None,
                        help="for serial:PORT and hdmi:MONITOR: opencv:SOURCE (a device index, /dev/videoN, a video "
                        "file or frames/%%04d.png) or, for serial:PORT, sim:SPOOL_DIR (the emulator's)")
    parser.add_argument("--calib", default=None, help="for serial:PORT and hdmi:MONITOR: the rig calibration (YAML)")
    parser.add_argument("--display-latency", type=float, default=None, metavar="SECONDS",
                        help="for hdmi:MONITOR: the wait between showing a pattern and grabbing its frame "
                        "(measure it with 'facescan rig latency')")
    _camera_controls(parser)
    parser.add_argument("--projector-gamma", type=float, default=1.0,
                        help="for hdmi:MONITOR: the projector's gamma, to linearise its light (default 1.0)")
    parser.add_argument("--resolution", default="640x480", help="simulated camera WxH (default 640x480)")
    parser.add_argument("--projector", default="1024x768", help="simulated projector WxH (default 1024x768)")
    parser.add_argument("--spp", type=int, default=4, help="simulated render samples per pixel (default 4)")


def _camera_controls(parser) -> None:
    parser.add_argument("--exposure", type=float, default=None,
                        help="opencv camera: exposure in the device's units (V4L2: 100 us steps); default: leave it")
    parser.add_argument("--gain", type=float, default=None, help="opencv camera: gain; default: leave it")
    parser.add_argument("--gamma", type=float, default=None, help="opencv camera: gamma; default: leave it")


def _finite_or_none(value, option: str):
    if value is not None and not math.isfinite(value):
        raise FacescanError(f"{option} must be a finite number, got {value}")
    return value


def _open_rig(args):
    """(rig, world) from the --rig options; world is None for hardware."""
    resolution = parse_size(args.resolution, "--resolution")
    projector = parse_size(args.projector, "--projector")
    latency = _finite_or_none(args.display_latency, "--display-latency")
    if latency is not None and latency < 0:
        raise FacescanError(f"--display-latency must be >= 0 s, got {latency}")
    from facescan.station.rigs import open_rig

    rig, world = open_rig(args.rig, camera=args.camera, calib=args.calib, spp=args.spp, resolution=resolution,
                          projector=projector, display_latency=latency,
                          exposure=_finite_or_none(args.exposure, "--exposure"),
                          gain=_finite_or_none(args.gain, "--gain"), gamma=_finite_or_none(args.gamma, "--gamma"),
                          projector_gamma=_finite_or_none(args.projector_gamma, "--projector-gamma"))
    refused = getattr(getattr(rig, "camera", None), "refused", None)
    if refused:
        print(f"facescan: the camera refused {', '.join(map(str, refused))}; scanning with its own values",
              file=sys.stderr)
    return rig, world


def register(tree) -> None:
    """Add `scan`, `stream`, `console` and `rig probe` to the command tree."""
    scan = tree.add("scan", help="capture one scan with a rig and write the capture directory")
    _rig_options(scan)
    scan.add_argument("--subject-seed", type=int, default=0, help="simulated rigs: who is in view (default 0)")
    scan.add_argument("--expression", default=None, help="simulated rigs: standard expression name (default neutral)")
    scan.add_argument("--out", required=True, help="capture directory to write (must not exist or be empty)")
    scan.set_defaults(func=_scan)

    stream = tree.add("stream", help="stream scans through the whole pipeline with a time budget per stage")
    _rig_options(stream, default="emulated")
    stream.add_argument("--gallery", required=True, help="SQLite gallery file")
    action = stream.add_mutually_exclusive_group(required=True)
    action.add_argument("--enroll", metavar="NAME", help="enroll every scan under NAME (simulated: NAME-<seed>)")
    action.add_argument("--identify", action="store_true", help="identify every scan against the gallery")
    stream.add_argument("--runs", type=int, default=3, help="number of scans (default 3)")
    stream.add_argument("--subject-seeds", default="0", help="simulated rigs: subjects cycled through, e.g. 1,2,3")
    stream.add_argument("--expressions", default="neutral", help="simulated rigs: expressions cycled through")
    stream.add_argument("--sequential", action="store_true", help="one scan at a time (the baseline for throughput)")
    stream.add_argument("--log", default=None, help="append JSON-lines timing records here")
    stream.set_defaults(func=_stream)

    console = tree.add("console", help="the live capture console (keyboard-driven terminal UI)")
    _rig_options(console)
    console.add_argument("--gallery", required=True, help="SQLite gallery file (created if missing)")
    console.add_argument("--subject-seeds", default="0,1,2", help="simulated rigs: subjects the 'n' key cycles through")
    console.add_argument("--expressions", default="neutral,smile_mild,jaw_open_half",
                         help="simulated rigs: expressions the 'n' key cycles through")
    console.add_argument("--threshold", type=float, default=None, help="verification threshold (default: the gallery's)")
    console.set_defaults(func=_console)

    probe = tree.add("probe", group="rig", help="handshake with a rig controller and print its status")
    probe.add_argument("--port", required=True, help="serial device, e.g. /dev/ttyACM0 or a pty from 'facescan sim firmware'")
    probe.add_argument("--timeout", type=float, default=1.0, help="seconds to wait per reply (default 1.0)")
    probe.add_argument("--retries", type=int, default=3, help="resends per command (default 3)")
    probe.add_argument("--json", action="store_true", help="print JSON instead of text")
    probe.set_defaults(func=_probe)

    latency = tree.add("latency", group="rig",
                       help="measure an HDMI rig's display latency with its own camera (for --display-latency)")
    latency.add_argument("--rig", required=True, help="hdmi:MONITOR[@XDISPLAY]")
    latency.add_argument("--camera", required=True, help="opencv:SOURCE: the camera that will scan, aimed at the "
                         "projected area")
    _camera_controls(latency)
    latency.add_argument("--max-delay", type=float, default=0.5, help="longest wait tried, s (default 0.5)")
    latency.add_argument("--step", type=float, default=0.01, help="wait step, s (default 0.01)")
    latency.add_argument("--trials", type=int, default=3, help="white/black switches per wait (default 3)")
    latency.add_argument("--json", action="store_true", help="print JSON instead of text")
    latency.set_defaults(func=_latency)


def _latency(args) -> int:
    for option, value in (("--max-delay", args.max_delay), ("--step", args.step)):
        if not (math.isfinite(value) and value > 0):
            raise FacescanError(f"{option} must be a positive number of seconds, got {value}")
    if args.trials < 1:
        raise FacescanError(f"--trials must be at least 1, got {args.trials}")
    from facescan.station.rigs import measure_display_latency

    result = measure_display_latency(args.rig, args.camera, max_delay_s=args.max_delay, step_s=args.step,
                                     trials=args.trials, exposure=_finite_or_none(args.exposure, "--exposure"),
                                     gain=_finite_or_none(args.gain, "--gain"),
                                     gamma=_finite_or_none(args.gamma, "--gamma"))
    result = {k: v for k, v in result.items() if k not in ("black", "white")}  # the reference frames are images
    if args.json:
        print(json.dumps(result, indent=1, default=float))
    else:
        print(f"display latency of {args.rig} seen by {result['camera']}: {result['latency_s']:.3f} s "
              f"(scan with --display-latency {result['latency_s']:.3f})")
    return 0


def _probe(args) -> int:
    from facescan.acquisition.serial_rig import probe

    info = probe(args.port, reply_timeout=args.timeout, retries=args.retries)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"rig on {args.port}: firmware {info['firmware']!r}, protocol {info['protocol_version']}, "
              f"projector {info['projector_width']}x{info['projector_height']}")
        print(f"state {info['state']}, pattern shown {info['shown_pattern']}, frames exposed {info['frame_counter']}, "
              f"retries {info['stats']['retries']}, garbage bytes {info['stats']['garbage_bytes']}")
    return 0


def _scan(args) -> int:
    subject_seed = check_seed(args.subject_seed, "--subject-seed")
    out = check_output_dir(args.out, "--out", must_be_empty=True)
    from tqdm import tqdm

    from facescan.acquisition.capture import write_capture
    from facescan.acquisition.patterns import default_spec

    rig, world = _open_rig(args)
    try:
        if world is not None:
            world.place(subject_seed, expression=args.expression)
        spec = default_spec(*rig.calibration.projector_size)
        with tqdm(total=spec.n_frames, desc="capture", unit="frame", file=sys.stderr) as bar:
            capture = rig.capture(spec, progress=lambda done, total: bar.update(done - bar.n))
        meta = dict(capture.meta, subject=world.subject_info if world is not None else None)
        clean_partials(out)
        write_capture(out, capture.frames, spec, calibration=capture.calibration, meta=meta,
                      ground_truth=world.ground_truth() if world is not None else None)
    finally:
        rig.close()
    print(f"wrote {out} ({spec.n_frames} frames, {capture.camera_size[0]}x{capture.camera_size[1]})")
    return 0


def _stream(args) -> int:
    seeds = parse_seeds(args.subject_seeds, "--subject-seeds")
    expressions = parse_names(args.expressions, "--expressions")
    if args.runs < 1:
        raise FacescanError(f"--runs must be at least 1 (the number of scans), got {args.runs}")
    if args.log:
        check_output_file(args.log, "--log")  # appended to: an existing log is kept

    from facescan.station.pipeline import TimingLog
    from facescan.station.station import ScanStation, stream_jobs

    def on_record(record):
        if record.get("type") == "stage" and record.get("overrun"):
            print(f"  scan {record['scan']}: {record['stage']} took {record['seconds']:.3f} s, "
                  f"over its {record['budget_s']:.3f} s budget", file=sys.stderr)
        elif record.get("type") == "scan":
            status = "ok" if record["status"] == "ok" else f"FAILED ({record['error']})"
            print(f"scan {record['scan']}: {status}, latency {record['latency_s']:.2f} s", file=sys.stderr)

    rig, world = _open_rig(args)
    log = TimingLog(args.log, on_record=on_record)
    station = None
    try:
        station = ScanStation(rig, args.gallery)
        action = "identify" if args.identify else "enroll"
        jobs = stream_jobs(world, runs=args.runs, action=action, name=args.enroll, subject_seeds=seeds,
                           expressions=expressions)
        done = station.stream(jobs, log=log, streaming=not args.sequential)
    finally:
        if station is not None:
            station.close()
        log.close()
        rig.close()
    correct = 0
    for item in done:
        job = item.value
        decision = job.decision or {}
        truth = job.label.get("subject_seed")
        hit = action == "identify" and decision.get("name", "").rsplit("-", 1)[-1] == str(truth)
        correct += hit
        print(f"{item.scan:>3}  subject {truth}  {job.label.get('expression', ''):<16} "
              f"{decision.get('verdict', 'FAILED'):<10} {decision.get('name', item.error or '')}"
              f"{'  (correct)' if hit else ''}")
    summary = log.records[-1]
    print(f"{summary['ok']}/{summary['scans']} scans in {summary['seconds']:.1f} s "
          f"({summary['throughput_scans_per_s']:.3f} scans/s)"
          + (f"; {correct}/{len(done)} identified correctly" if action == "identify" and world is not None else ""))
    if args.log:
        print(f"timing log: {args.log} (report: facescan report timing {args.log} --out DIR)")
    return 0 if summary["ok"] == summary["scans"] else 1


def _console(args) -> int:
    seeds = parse_seeds(args.subject_seeds, "--subject-seeds")
    expressions = parse_names(args.expressions, "--expressions")
    from facescan.station.commands.recognition import check_threshold
    check_threshold(args.threshold)

    from facescan.station.console import CaptureConsole
    from facescan.station.station import ScanStation

    rig, world = _open_rig(args)
    try:
        station = ScanStation(rig, args.gallery, threshold=args.threshold)
        if world is not None:
            station.cycle_subjects(seeds, expressions)
        CaptureConsole(station).run()
    finally:
        rig.close()
    return 0
