"""Where facescan finds the data it does not ship, and how a user points it elsewhere.

Settings are environment variables read when asked for (no import-time state):

FACESCAN_DATA
    Folder holding `ict-facekit/` and `procam-graycode/`. Default: `../shared/data`
    next to the project root (the folder that holds `pyproject.toml`), which is
    where the tests and CI find it.
"""

from __future__ import annotations

import os
from pathlib import Path

from facescan.errors import DataNotFoundError

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DATA_SETTING = "FACESCAN_DATA"
DEFAULT_DATA_DIR = PROJECT_ROOT.parent / "shared" / "data"


def data_dir() -> Path:
    """The data folder: `$FACESCAN_DATA` if set, else `<project root>/../shared/data`."""
    value = os.environ.get(DATA_SETTING)
    return Path(value).expanduser().resolve() if value else DEFAULT_DATA_DIR.resolve()


def data_file(relative: str) -> Path:
    """Path of `relative` inside the data folder; raises `DataNotFoundError` naming the setting if absent."""
    path = data_dir() / relative
    if not path.exists():
        source = f"${DATA_SETTING}={os.environ[DATA_SETTING]}" if DATA_SETTING in os.environ \
            else f"the default {DEFAULT_DATA_DIR} (set {DATA_SETTING} to change it)"
        raise DataNotFoundError(
            f"facescan data not found: {path} does not exist. The data folder comes from {source}; "
            f"point {DATA_SETTING} at the folder that holds '{relative.split('/')[0]}/'."
        )
    return path
