"""The `facescan` command line: one entry point, subcommands contributed by each subsystem.

Each module in `COMMAND_MODULES` has a `register(tree)` function that adds its
subcommands to a `CommandTree`; every subcommand sets `func(args) -> int`.
A `FacescanError` (bad input, missing data) is printed as one clear line and
exits with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from facescan import __version__
from facescan.errors import FacescanError

# Importing is deferred to `build_parser` so `facescan --help` stays fast and a
# broken optional subsystem names itself instead of breaking every command.
COMMAND_MODULES = (
    "facescan.station.commands.sim_dataset",          # sim dataset
    "facescan.station.commands.sim_scan",              # sim scan
    "facescan.station.commands.sim_calib_target",  # sim calib-target
    "facescan.station.commands.recognition",          # canonize, enroll, identify, verify, eval, demo
    "facescan.station.commands.sweep",   # sweep
    "facescan.station.commands.reconstruct",          # reconstruct
    "facescan.station.commands.calibrate",          # calibrate
    "facescan.station.commands.rig",      # rig probe, report timing
    "facescan.station.commands.sim_firmware",         # sim firmware
)

GROUPS = {
    "sim": "simulated subjects, datasets and the simulated rig",
    "rig": "the scanner hardware: probe a controller on a serial line",
    "report": "reports from run logs",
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
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(tree)
    parser.set_defaults(func=lambda args: _print_help(parser))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FacescanError as error:
        print(f"facescan: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facescan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
