"""The `facescan` command line: one entry point, subcommands contributed by the modules of `commands/`.

Each module in `COMMAND_MODULES` has a `register(tree)` function that adds its
subcommands to a `CommandTree`; every subcommand sets `func(args) -> int`.

Every command fails through `main`: an expected failure (a `FacescanError`; an
`OSError` that is the user's to fix, such as a missing file, a denied permission,
a full disk or a read-only file system; a busy, read-only or unopenable SQLite
gallery; Ctrl-C) is printed as one line, `facescan: error: <what was wrong>
(<path>): <what to do>`, with exit status 2. Anything else is a bug: it keeps its
traceback, followed by a line asking for a bug report, with exit status 1.
"""

from __future__ import annotations

import argparse
import errno
import sys
import traceback

from facescan import __version__
from facescan.errors import FacescanError
# Building the parser is all `facescan --help` does: a command module imports numpy, OpenCV or Mitsuba
# inside its command functions, not at its top or in its `register`.
from facescan.station.commands import (calibrate, calibration_files, codes, demo, evaluation, reconstruct, recognition,
                                       reports, scanner, sim, sweep)

COMMAND_MODULES = (
    sim,          # sim dataset, sim scan, sim calib-target, sim firmware
    recognition,  # canonize, enroll, identify, verify
    evaluation,   # eval
    demo,         # demo
    sweep,        # sweep
    reconstruct,  # reconstruct
    calibrate,    # calibrate
    calibration_files,  # calibration convert
    scanner,      # scan, stream, console, rig probe
    reports,      # report timing
    codes,        # code train
)

GROUPS = {
    "sim": "simulated subjects, datasets and the simulated rig",
    "rig": "the scanner hardware: probe a controller on a serial line, measure an HDMI rig's display latency",
    "report": "reports from run logs",
    "calibration": "calibration files: convert another tool's calibration to facescan's YAML",
    "gallery": "gallery maintenance: rebuild signatures from the stored crops",
    "code": "the compact face code: train it on a training dataset",
}


class CommandTree:
    """The parser's subcommand tree: top-level commands and named groups (`facescan sim ...`)."""

    def __init__(self, parser: argparse.ArgumentParser):
        self._top = parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}

    def add(self, name: str, *, group: str | None = None, **kwargs) -> argparse.ArgumentParser:
        """Add subcommand `name` (under `group` if given) and return its parser."""
        kwargs.setdefault("description", kwargs.get("help"))
        if group is None:
            return self._top.add_parser(name, **kwargs)
        if group not in self._groups:
            group_parser = self._top.add_parser(group, help=GROUPS[group], description=GROUPS[group])
            self._groups[group] = group_parser.add_subparsers(dest=f"{group}_command", metavar="COMMAND")
            group_parser.set_defaults(func=lambda args, p=group_parser: _print_help(p))
        return self._groups[group].add_parser(name, **kwargs)


def _print_help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facescan",
        description="Coded-light 3D face scanning and expression-invariant face recognition.",
    )
    parser.add_argument("--version", action="version", version=f"facescan {__version__}")
    tree = CommandTree(parser)
    for module in COMMAND_MODULES:
        module.register(tree)
    parser.set_defaults(func=lambda args: _print_help(parser))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("facescan: error: interrupted before the command finished: nothing half-written is kept under the "
              "output's name; run the command again", file=sys.stderr)
        return 2
    except Exception as error:  # the one place a command's failure becomes an exit status
        line = expected_failure(error, gallery=getattr(args, "gallery", None))
        if line is None:
            traceback.print_exc()
            print(f"facescan: internal error: this is a bug in facescan {__version__}, not a problem with your input; "
                  "please report it with the command you ran and the traceback above", file=sys.stderr)
            return 1
        print(f"facescan: error: {line}", file=sys.stderr)
        return 2


# OSError kinds the user can fix, and what to do about each.
USER_OS_ERRORS = {
    errno.ENOENT: "check the path (a file or folder it names does not exist)",
    errno.EACCES: "check its permissions, or choose a path you may use",
    errno.EPERM: "check its permissions, or choose a path you may use",
    errno.EISDIR: "give the path of a file, not a folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder: choose another path",
    errno.ENOSPC: "free some disk space or write somewhere else",
    errno.EDQUOT: "free some of your disk quota or write somewhere else",
    errno.EROFS: "write somewhere else: that file system is mounted read-only",
}

# SQLite failures the user can fix (message fragment -> what was wrong, what to do); SQLite names no file.
USER_SQLITE_ERRORS = {
    "database is locked": ("the gallery is locked by another writer",
                           "wait until the other enrollment or station using it finishes, then run the command again"),
    "readonly": ("the gallery cannot be written (read-only file or folder)",
                 "make the gallery file and its folder writable, or use another --gallery"),
    "unable to open": ("the gallery could not be opened",
                       "check that its folder exists and that you may read and write there"),
    "disk is full": ("the disk holding the gallery is full", "free some disk space, then run the command again"),
}


def expected_failure(error: BaseException, *, gallery=None) -> str | None:
    """The one-line message of a failure the user can fix, without its 'facescan: error: ' prefix; None for a bug.

    `gallery` is the command's gallery path, named in the message of a SQLite failure.
    """
    if isinstance(error, FacescanError):
        return str(error)
    if isinstance(error, OSError) and error.errno in USER_OS_ERRORS:
        what = (error.strerror or type(error).__name__).lower()
        paths = " -> ".join(str(p) for p in (error.filename, error.filename2) if p is not None)
        return f"{what} ({paths}): {USER_OS_ERRORS[error.errno]}" if paths else f"{what}: {USER_OS_ERRORS[error.errno]}"
    if type(error).__module__ == "sqlite3" and type(error).__name__ == "OperationalError":
        text = str(error)
        for fragment, (what, advice) in USER_SQLITE_ERRORS.items():
            if fragment in text:
                where = f" ({gallery})" if gallery else ""
                return f"{what}, SQLite says {text!r}{where}: {advice}"
    return None


if __name__ == "__main__":
    sys.exit(main())
