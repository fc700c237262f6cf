"""HDMI projector benchmark on a virtual display (Xvfb): upload, present and present-to-readback times, and whole scans.

1. `HdmiProjector.load` of the default pattern set for the screen size.
2. Per pattern: `show` (draw, swap, glFinish, XSync) and the time from the
   start of `show` until the X framebuffer holds the pattern bit for bit,
   polled by reading the framebuffer file (Xvfb -fbdir); `polls_after_show`
   counts reads that still saw the old screen after `show` returned (0 means
   the frame was on the screen when `show` returned).
3. A whole software-synchronised scan (`SoftwareSyncRig`, display latency 0)
   with `FramebufferCameraDouble` as the camera, and whether it decodes to the
   projector pixels.
4. `calibrate_display_latency` against that camera double with no lag and with
   `--lag` seconds of lag.

Under Xvfb there is no monitor, so no vsync wait and no projector delay: these
are the host's share of the latency. On a real rig, measure the rest with
`facescan rig latency` (see docs/building-a-rig.md). Prints JSON.

    python benchmarks/bench_hdmi_projector.py [--size 1024x768] [--repeats 3] [--lag 0.05]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facescan.acquisition.cameras import FramebufferCameraDouble, read_xwd  # noqa: E402
from facescan.acquisition.decoding import decode  # noqa: E402
from facescan.acquisition.patterns import default_spec, generate_patterns  # noqa: E402
from facescan.acquisition.projectors import HdmiProjector, VirtualDisplay, display_levels  # noqa: E402
from facescan.acquisition.rig import SoftwareSyncRig, calibrate_display_latency  # noqa: E402
from facescan.calibration.model import RigCalibration  # noqa: E402


def present_times(screen, projector, patterns) -> dict:
    show_s, readback_s, polls = [], [], []
    for k, pattern in enumerate(patterns):
        expected = display_levels(pattern)
        start = time.perf_counter()
        projector.show(k)
        show_s.append(time.perf_counter() - start)
        stale = 0
        while not np.array_equal(read_xwd(screen.framebuffer)[:, :, 1], expected):
            stale += 1
            if time.perf_counter() - start > 2.0:
                raise SystemExit(f"pattern {k} never reached the framebuffer")
        readback_s.append(time.perf_counter() - start)
        polls.append(stale)
    return {"show_median_s": statistics.median(show_s), "show_max_s": max(show_s),
            "present_to_readback_median_s": statistics.median(readback_s),
            "present_to_readback_max_s": max(readback_s), "polls_after_show_max": max(polls)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="1024x768")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lag", type=float, default=0.05)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    spec = default_spec(width, height)
    patterns = generate_patterns(spec)
    out = {"size": [width, height], "n_patterns": spec.n_frames}
    with VirtualDisplay(width, height) as screen, HdmiProjector(0, x_display=screen.name) as projector:
        loads, runs = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            projector.load(patterns)
            loads.append(time.perf_counter() - start)
            runs.append(present_times(screen, projector, patterns))
        out["load_median_s"] = statistics.median(loads)
        out["present"] = {key: (max if key.endswith("max_s") or key.endswith("max") else statistics.median)(
            [run[key] for run in runs]) for key in runs[0]}

        matrix = np.array([[1000.0, 0, width / 2], [0, 1000.0, height / 2], [0, 0, 1]])
        calibration = RigCalibration(matrix, np.zeros(5), (width, height), matrix, np.zeros(5), (width, height),
                                     np.eye(3), np.array([100.0, 0, 0]))
        camera = FramebufferCameraDouble(screen.framebuffer)
        rig = SoftwareSyncRig(projector, camera, calibration, display_latency_s=0.0)
        scans = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            capture = rig.capture(spec)
            scans.append(time.perf_counter() - start)
        decoded = decode(capture.frames, spec)
        columns = np.arange(width)[None, :]
        out["scan"] = {"median_s": statistics.median(scans), "per_frame_s": statistics.median(scans) / spec.n_frames,
                       "decodes_to_projector_pixels": bool(decoded.valid.all()
                                                           and np.array_equal(np.rint(decoded.proj_x),
                                                                              np.broadcast_to(columns, (height, width))))}
        out["latency_calibration"] = {}
        for lag in (0.0, args.lag):
            camera = FramebufferCameraDouble(screen.framebuffer, lag_s=lag)
            try:
                start = time.perf_counter()
                result = calibrate_display_latency(projector, camera, max_delay_s=max(0.2, 3 * lag), step_s=0.01)
                out["latency_calibration"][f"lag_{lag:g}_s"] = {"latency_s": result["latency_s"],
                                                                 "took_s": time.perf_counter() - start}
            finally:
                camera.close()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
