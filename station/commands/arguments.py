"""Parsers of the command-line values several commands share: sizes (640x480), comma lists and seeds.

Each takes the option's text (or argparse's int) and the option's name, and
raises `FacescanError` naming the option, so a bad value is one
`facescan: error:` line with exit status 2, checked before anything slow starts.
"""

from __future__ import annotations

import re

from facescan.errors import FacescanError

# Camera and projector sides, pixels: below 16 a pattern or a face has no room; above 8192 is a typo, not a device.
MIN_SIDE_PX = 16
MAX_SIDE_PX = 8192

_SIZE = re.compile(r"\s*([0-9]+)\s*[xX]\s*([0-9]+)\s*")
_SEED = re.compile(r"[0-9]+")


def parse_size(text: str, option: str = "the size") -> tuple[int, int]:
    """(width, height) in pixels from 'WIDTHxHEIGHT', each side within MIN_SIDE_PX..MAX_SIDE_PX."""
    match = _SIZE.fullmatch(str(text))
    if not match:
        raise FacescanError(f"{option} must be WIDTHxHEIGHT in pixels, e.g. 640x480; got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if not (MIN_SIDE_PX <= width <= MAX_SIDE_PX and MIN_SIDE_PX <= height <= MAX_SIDE_PX):
        raise FacescanError(f"{option} {width}x{height} is out of range: give WIDTHxHEIGHT with "
                            f"{MIN_SIDE_PX}..{MAX_SIDE_PX} pixels per side")
    return width, height


def parse_names(text: str, option: str) -> list[str]:
    """The non-empty items of a comma-separated list, e.g. 'neutral,smile_mild'; at least one."""
    names = [item.strip() for item in str(text).split(",") if item.strip()]
    if not names:
        raise FacescanError(f"{option} needs at least one name (comma-separated), got {text!r}")
    return names


def check_seed(value: int, option: str) -> int:
    """`value` if it can seed the simulation (an integer >= 0)."""
    if value < 0:
        raise FacescanError(f"{option} must be a seed >= 0, got {value}")
    return value


def parse_seeds(text: str, option: str) -> list[int]:
    """Seeds from a comma-separated list, e.g. '1,2,3'; at least one, each an integer >= 0."""
    seeds = []
    for item in parse_names(text, option):
        if not _SEED.fullmatch(item):
            raise FacescanError(f"{option} must be comma-separated seeds (integers >= 0), e.g. 1,2,3; got {text!r}")
        seeds.append(int(item))
    return seeds
