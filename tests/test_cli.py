"""The command line as a whole: every subcommand's --help, the shared argument parsers, and bad values refused
as one `facescan: error:` line with exit status 2 before any work starts."""

import argparse
import subprocess
import sys

import pytest

from facescan.errors import FacescanError
from facescan.station.cli import build_parser, main
from facescan.station.commands.arguments import (MAX_SIDE_PX, MIN_SIDE_PX, check_seed, parse_names, parse_seeds,
                                                 parse_size)


def command_paths(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """Every command path of the parser tree, the root and the groups (`sim`, `rig`, `report`) included."""
    yield path
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from command_paths(sub, path + (name,))


PATHS = sorted(command_paths(build_parser()))


def test_the_tree_has_every_command():
    leaves = {" ".join(p) for p in PATHS if p}
    expected = {"sim", "sim dataset", "sim scan", "sim calib-target", "sim firmware", "canonize", "enroll", "identify",
                "verify", "eval", "sweep", "demo", "reconstruct", "calibrate", "scan", "stream", "console", "rig",
                "rig probe", "rig latency", "report", "report timing", "calibration", "calibration convert",
                "gallery", "gallery rebuild", "code", "code train"}
    assert leaves == expected


@pytest.mark.parametrize("path", PATHS, ids=lambda p: " ".join(p) or "facescan")
def test_every_command_has_help(path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*path, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {' '.join(('facescan',) + path)}")


def test_a_group_without_its_command_prints_its_help_and_fails(capsys):
    assert main(["sim"]) == 2
    assert "calib-target" in capsys.readouterr().out


def test_help_loads_no_simulation_or_recognition_package():
    """Building the parser imports no renderer, JIT, solver or UI package: those stay inside the commands."""
    heavy = ("numba", "mitsuba", "drjit", "scipy", "matplotlib", "trimesh", "textual", "potpourri3d", "serial")
    code = ("import sys; from facescan.station.cli import build_parser; build_parser(); "
            f"print(','.join(m for m in {heavy!r} if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == ""


# ----------------------------------------------------------------------------- the parsers themselves
def test_parse_size_reads_width_by_height():
    assert parse_size("640x480", "--resolution") == (640, 480)
    assert parse_size(" 1024 X 768 ", "--projector") == (1024, 768)
    assert parse_size(f"{MIN_SIDE_PX}x{MAX_SIDE_PX}") == (MIN_SIDE_PX, MAX_SIDE_PX)


@pytest.mark.parametrize("text", ["0x480", "640x0", "abc", "", "640", "640x480x3", "-640x480", "640.5x480",
                                  f"{MIN_SIDE_PX - 1}x480", f"640x{MAX_SIDE_PX + 1}", "６４０x480"])
def test_parse_size_refuses_anything_else_naming_the_option(text):
    with pytest.raises(FacescanError, match="--resolution.*WIDTHxHEIGHT"):
        parse_size(text, "--resolution")


def test_lists_and_seeds():
    assert parse_names("neutral, smile_mild,,jaw_open_half", "--expressions") == ["neutral", "smile_mild",
                                                                                  "jaw_open_half"]
    assert parse_seeds("1, 2,3", "--subject-seeds") == [1, 2, 3]
    assert check_seed(0, "--seed") == 0
    for bad in ("1,x", "-1", "1.5", " , "):
        with pytest.raises(FacescanError, match="--subject-seeds"):
            parse_seeds(bad, "--subject-seeds")
    with pytest.raises(FacescanError, match="--expressions"):
        parse_names(",", "--expressions")
    with pytest.raises(FacescanError, match="--seed"):
        check_seed(-1, "--seed")


# ----------------------------------------------------------------------------- bad values on the command line
# Every command that takes a size: (argv before the size option, its size options); paths relative to the test's folder.
SIZE_COMMANDS = {
    "sim dataset": (["sim", "dataset", "--subjects", "1", "--out", "db"], ("--resolution",)),
    "sim scan": (["sim", "scan", "--subject-seed", "1", "--out", "capture"], ("--resolution", "--projector")),
    "sim calib-target": (["sim", "calib-target", "--out", "target"], ("--resolution", "--projector")),
    "sim firmware": (["sim", "firmware", "--seconds", "0.1"], ("--resolution", "--projector")),
    "scan": (["scan", "--out", "capture"], ("--resolution", "--projector")),
    "stream": (["stream", "--gallery", "gallery.sqlite", "--enroll", "x"], ("--resolution", "--projector")),
    "console": (["console", "--gallery", "gallery.sqlite"], ("--resolution", "--projector")),
    "calibrate": (["calibrate", ".", "--board", "chessboard:6x8:20", "--out", "calib.yaml"], ("--projector",)),
}


def refused_with_one_line(argv, capsys) -> str:
    """The one error line of a command that must fail with status 2 and print nothing else."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("facescan: error: "), err
    return lines[0]


@pytest.mark.parametrize("command", sorted(SIZE_COMMANDS))
@pytest.mark.parametrize("bad", ["0x480", "abc"])
def test_a_bad_size_is_one_error_line(command, bad, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv, options = SIZE_COMMANDS[command]
    for option in options:
        line = refused_with_one_line([*argv, option, bad], capsys)
        assert option in line and bad in line
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("argv, option", [
    (["stream", "--enroll", "x", "--subject-seeds", "1,x"], "--subject-seeds"),
    (["stream", "--identify", "--expressions", ","], "--expressions"),
    (["console", "--subject-seeds", "-2"], "--subject-seeds"),
    (["scan", "--out", "capture", "--subject-seed", "-1"], "--subject-seed"),
    (["sim", "scan", "--out", "capture", "--subject-seed", "1", "--seed", "-1"], "--seed"),
    (["sim", "dataset", "--subjects", "1", "--out", "db", "--seed", "-5"], "--seed"),
    (["sim", "firmware", "--subject-seed", "-1", "--seconds", "0.1"], "--subject-seed"),
    (["sim", "calib-target", "--out", "target", "--seed", "-1"], "--seed"),
])
def test_bad_seeds_and_lists_are_one_error_line(argv, option, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    gallery = ["--gallery", "gallery.sqlite"] if argv[0] in ("stream", "console") else []
    line = refused_with_one_line([*argv, *gallery], capsys)
    assert option in line
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_demo_needs_a_subject(capsys):
    assert "at least 1 subject" in refused_with_one_line(["demo", "--subjects", "0"], capsys)
