"""The live capture console: a keyboard-driven terminal UI for the operator of a scanning station.

It shows the rig's status (connected, firmware, retries, faults), the capture's
progress, a preview of the last frame and depth map, each stage's time against
its budget, and the result (identity, score, accept/reject). Keys: c capture,
e enroll, i identify, v verify, s stream on/off, n next subject (simulated
rigs only: who steps in front of the scanner), q quit.

The console drives a station object (`facescan.station.station.ScanStation`) and
does no scanning itself: every action runs in a worker thread and reports back
through `call_from_thread`, so the screen never freezes during a 5-second scan.
"""

from __future__ import annotations

import numpy as np
from rich.text import Text
from textual import work
from textual.app import App, ComposeResult
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Header, Input, Label, ProgressBar, Static

SHADES = " .:-=+*#%@"


def ascii_preview(image: np.ndarray | None, width: int = 40, height: int = 14, *, crop: np.ndarray | None = None) -> Text:
    """A grayscale image (H, W) as a block of shaded characters; NaN pixels stay blank.

    `crop` (H, W) bool limits the picture to the bounding box of its True
    pixels (the face rather than the whole field of view). Terminal cells are
    about twice as tall as wide, which the sampling accounts for.
    """
    if image is None:
        return Text("(no capture yet)", style="dim")
    image = np.asarray(image, dtype=np.float64)
    if crop is not None and crop.any():
        rows, cols = np.flatnonzero(crop.any(1)), np.flatnonzero(crop.any(0))
        image = image[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    H, W = image.shape
    # Fit the picture in width x height cells keeping its aspect (a cell is ~2x taller than wide).
    scale = max(W / width, H / (2 * height))
    w, h = max(1, min(width, round(W / scale))), max(1, min(height, round(H / (2 * scale))))
    rows = (np.arange(h) * H // h)[:, None]
    cols = (np.arange(w) * W // w)[None, :]
    small = image[rows, cols]
    finite = np.isfinite(small)
    if not finite.any():
        return Text("(nothing valid)", style="dim")
    lo, hi = np.percentile(small[finite], [2, 98])
    level = np.clip((small - lo) / max(hi - lo, 1e-9), 0, 1)
    index = np.where(finite, np.rint(level * (len(SHADES) - 1)), 0).astype(int)
    return Text("\n".join("".join(SHADES[i] for i in row) for row in index))


class NamePrompt(ModalScreen[str | None]):
    """Asks for a subject name (enroll, verify); Enter confirms, Escape cancels."""

    BINDINGS = [("escape", "cancel", "Cancel")]

    def __init__(self, question: str):
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        with Vertical(id="prompt"):
            yield Label(self.question)
            yield Input(placeholder="name", id="name")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.dismiss(event.value.strip() or None)

    def action_cancel(self) -> None:
        self.dismiss(None)


class CaptureConsole(App):
    """The operator's console over a `ScanStation`."""

    TITLE = "facescan capture console"
    CSS = """
    #left { width: 46; }
    #rig, #result { border: round $accent; height: auto; padding: 0 1; }
    #frame, #depth { border: round $primary; height: 16; width: 44; }
    #timings { border: round $primary; height: 1fr; }
    #prompt { width: 50; height: auto; border: thick $accent; padding: 1 2; background: $surface; }
    NamePrompt { align: center middle; }
    """
    BINDINGS = [
        ("c", "capture", "Capture"), ("e", "enroll", "Enroll"), ("i", "identify", "Identify"),
        ("v", "verify", "Verify"), ("s", "stream", "Stream on/off"), ("n", "next_subject", "Next subject (sim)"),
        ("q", "quit", "Quit"),
    ]

    def __init__(self, station):
        super().__init__()
        self.station = station
        self.streaming = False
        self.last_result = None
        self.busy = False

    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal():
            with Vertical(id="left"):
                yield Static("rig: connecting...", id="rig")
                yield ProgressBar(total=1, show_eta=False, id="progress")
                yield Static(ascii_preview(None), id="frame")
                yield Static(ascii_preview(None), id="depth")
            with Vertical():
                yield Static("result: none yet", id="result")
                yield DataTable(id="timings")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#frame", Static).border_title = "last frame"
        self.query_one("#depth", Static).border_title = "depth map"
        self.query_one("#rig", Static).border_title = "rig"
        self.query_one("#result", Static).border_title = "result"
        table = self.query_one("#timings", DataTable)
        table.border_title = "stage timings"
        table.add_columns("stage", "seconds", "budget", "")
        self.refresh_status()

    # ------------------------------------------------------------------ display
    def refresh_status(self) -> None:
        status = self.station.rig_status()
        faults = status.get("faults") or "none"
        text = (f"{'connected' if status.get('connected') else 'NOT CONNECTED'} · {status.get('rig', '?')}\n"
                f"firmware {status.get('firmware', '?')} · retries {status.get('retries', 0)} · faults {faults}\n"
                f"gallery {status.get('gallery', '?')} ({status.get('enrolled', 0)} enrolled)"
                + (f"\nin view: {status['in_view']}" if status.get("in_view") else "")
                + (" · STREAMING" if self.streaming else ""))
        self.query_one("#rig", Static).update(text)

    def show_progress(self, done: int, total: int) -> None:
        self.query_one("#progress", ProgressBar).update(total=total, progress=done)

    def show_result(self, result) -> None:
        self.last_result = result
        face = None if result.depth is None else np.isfinite(result.depth)
        if result.frame is not None:
            self.query_one("#frame", Static).update(ascii_preview(result.frame, crop=face))
        if result.depth is not None:
            # Near is bright: the nose stands out as it would in a photograph.
            self.query_one("#depth", Static).update(ascii_preview(-result.depth, crop=face))
        table = self.query_one("#timings", DataTable)
        table.clear()
        for stage, seconds in result.timings.items():
            budget = self.station.budgets.get(stage)
            over = budget is not None and seconds > budget
            table.add_row(stage, f"{seconds:.3f}", "-" if budget is None else f"{budget:.3f}",
                          Text("OVER", style="bold red") if over else Text("ok", style="green"))
        self.show_decision(result.decision)
        self.refresh_status()

    def show_decision(self, decision: dict | None) -> None:
        widget = self.query_one("#result", Static)
        if not decision:
            widget.update("result: scan processed (no decision asked)")
            return
        verdict = decision.get("verdict", "")
        style = "bold green" if verdict in ("ACCEPT", "ENROLLED", "IDENTIFIED") else "bold red"
        parts = [(verdict, style), f"  {decision.get('action', '')} ", (str(decision.get("name") or "-"), "bold")]
        if decision.get("action") != "enroll":
            parts.append(f"   score {decision.get('score', float('nan')):.4f}")
        if decision.get("threshold") is not None:
            parts.append(f"   threshold {decision['threshold']:.4f}")
        ranked = decision.get("ranked") or []
        if len(ranked) > 1:
            parts.append("\nnext: " + ", ".join(f"{name} {score:.4f}" for name, score in ranked[1:]))
        parts.append(f"\nmatcher {decision.get('matcher', '?')}")
        widget.update(Text.assemble(*parts))

    def show_error(self, message: str) -> None:
        self.query_one("#result", Static).update(Text(f"ERROR: {message}", style="bold red"))
        self.notify(message, severity="error", timeout=8)
        self.refresh_status()

    # ------------------------------------------------------------------ actions
    def action_capture(self) -> None:
        self.run_scan("capture")

    def action_identify(self) -> None:
        self.run_scan("identify")

    def action_enroll(self) -> None:
        self.push_screen(NamePrompt("Enroll the next scan as:"), lambda name: name and self.run_scan("enroll", name))

    def action_verify(self) -> None:
        self.push_screen(NamePrompt("Verify the next scan against:"), lambda name: name and self.run_scan("verify", name))

    def action_next_subject(self) -> None:
        step_in = getattr(self.station, "next_subject", None)
        if step_in is None:
            self.notify("a real rig: ask the next person to step in", severity="information")
            return
        self.notify(f"in view: {step_in()}")
        self.refresh_status()

    def action_stream(self) -> None:
        self.streaming = not self.streaming
        self.refresh_status()
        if self.streaming:
            self.stream_loop()

    def run_scan(self, action: str, name: str | None = None) -> None:
        if self.busy:
            self.notify("a scan is already running", severity="warning")
            return
        self.busy = True
        self.scan_worker(action, name)

    @work(thread=True, exclusive=True, group="scan")
    def scan_worker(self, action: str, name: str | None) -> None:
        try:
            result = self.station.scan(action, name=name,
                                       progress=lambda done, total: self.call_from_thread(self.show_progress, done, total))
            self.call_from_thread(self.show_result, result)
        except Exception as error:  # shown to the operator; the console stays up
            self.call_from_thread(self.show_error, str(error))
        finally:
            self.busy = False

    @work(thread=True, exclusive=True, group="stream")
    def stream_loop(self) -> None:
        import time
        while self.streaming:
            if not self.busy:
                self.busy = True
                try:
                    result = self.station.scan("identify", progress=lambda d, t: self.call_from_thread(self.show_progress, d, t))
                    self.call_from_thread(self.show_result, result)
                except Exception as error:
                    self.call_from_thread(self.show_error, str(error))
                finally:
                    self.busy = False
            time.sleep(0.05)
