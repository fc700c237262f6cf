"""The `facescan sim calib-target` command: render a printed board in several poses with the simulated rig."""

from __future__ import annotations

import json


def register(tree):
    """Add `facescan sim calib-target`."""
    from facescan.sim.calibration_target import DEFAULT_BOARD

    p = tree.add("calib-target", group="sim",
                 help="render a calibration board in N poses with the Mitsuba rig, as capture directories plus the "
                      "rig's true calibration")
    p.add_argument("--poses", type=int, default=12, help="number of board poses (default 12, the measured set; 6 or more)")
    p.add_argument("--out", required=True, help="folder to create (pose_NN/ captures, true_calibration.yaml)")
    p.add_argument("--board", default=DEFAULT_BOARD, help=f"printed board (default {DEFAULT_BOARD})")
    p.add_argument("--resolution", default="640x480", help="camera WxH (default 640x480)")
    p.add_argument("--projector", default="1024x768", help="projector WxH (default 1024x768)")
    p.add_argument("--spp", type=int, default=16, help="samples per camera pixel (default 16)")
    p.add_argument("--seed", type=int, default=0, help="render, pose jitter and noise seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from facescan.station.commands.calibrate import parse_size
    from facescan.sim.calibration_target import render_target

    resolution, projector = parse_size(args.resolution), parse_size(args.projector)
    bar = None
    if not args.json:
        from tqdm import tqdm
        bar = tqdm(total=args.poses, desc="rendering board poses", unit="pose")

    def progress(done, total):
        if bar is not None:
            bar.update(1)

    try:
        out = render_target(args.out, n_poses=args.poses, board=args.board, resolution=resolution,
                            projector=projector, spp=args.spp, seed=args.seed, overwrite=args.overwrite,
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
