"""The capture console, headless: keys pressed through Textual's pilot on a real station (Mitsuba rig, SQLite gallery)."""

import asyncio

import pytest

from facescan.station.console import CaptureConsole, ascii_preview
from facescan.sim.rigs import SimRig
from facescan.station.station import ScanStation
from facescan.sim.world import SimWorld


@pytest.fixture(scope="module")
def station(data_dir, tmp_path_factory):
    world = SimWorld(resolution=(320, 240), projector=(512, 384), spp=1)
    world.place(4)
    return ScanStation(SimRig(world), tmp_path_factory.mktemp("console") / "gallery.sqlite")


def screen_text(app) -> str:
    return "\n".join(str(widget.render()) for widget in app.query("Static"))


async def wait_until_idle(app, pilot, timeout=600):
    for _ in range(int(timeout / 0.2)):
        await pilot.pause(0.2)
        if not app.busy:
            return
    raise AssertionError("the console stayed busy")


@pytest.mark.slow
def test_operator_enrolls_then_identifies_by_keyboard(station, tmp_path):
    async def session():
        app = CaptureConsole(station)
        async with app.run_test(size=(120, 40)) as pilot:
            assert "connected" in screen_text(app)
            await pilot.press("i")  # identify with an empty gallery: a clear error, the console stays up
            await wait_until_idle(app, pilot)
            assert "empty" in screen_text(app) and "enroll someone first" in screen_text(app)
            await pilot.press("e")
            await pilot.pause(0.2)
            await pilot.press(*"alice", "enter")
            await pilot.pause(0.2)
            await wait_until_idle(app, pilot)
            assert "ENROLLED" in screen_text(app) and "alice" in screen_text(app)
            await pilot.press("i")
            await wait_until_idle(app, pilot)
            text = screen_text(app)
            assert "IDENTIFIED" in text and "alice" in text
            assert "1 enrolled" in text
            rows = app.query_one("#timings").row_count
            assert rows == 8  # every stage timed
            app.save_screenshot("console.svg", path=str(tmp_path))
        return app

    asyncio.run(session())
    assert (tmp_path / "console.svg").stat().st_size > 10_000


def test_escape_cancels_the_name_prompt(station):
    async def session():
        app = CaptureConsole(station)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.press("v")
            await pilot.pause(0.2)
            await pilot.press("escape")
            await pilot.pause(0.2)
            assert not app.busy and "none yet" in screen_text(app)

    asyncio.run(session())


def test_preview_of_an_image_and_of_nothing():
    import numpy as np
    ramp = np.tile(np.linspace(0, 1, 64), (32, 1))
    text = ascii_preview(ramp, width=10, height=2).plain.splitlines()
    assert text[0][0] == " " and text[0][-1] == "@"
    assert "no capture" in ascii_preview(None).plain
    assert "nothing valid" in ascii_preview(np.full((4, 4), np.nan)).plain
