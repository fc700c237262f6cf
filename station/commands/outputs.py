"""Checks of the paths commands write to (`--out FILE`, `--out DIR`), made before any slow work starts.

A writer of the project puts its output under a temporary sibling name and
renames it into place: `NAME.partial` (or `NAME.partial.EXT`) for a file,
`.NAME.partial-XXXX` for a folder. A run killed mid-write leaves that sibling
behind; `clean_partials` removes such leftovers on the next write to the same
target. Every check raises `FacescanError` naming the option and the path.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from facescan.errors import FacescanError


def check_output_file(path: str | Path, option: str, *, overwrite: bool = True) -> Path:
    """`path` as a Path if a file can be written there: not a folder, its parent a writable folder (or creatable)."""
    path = Path(path)
    if path.is_dir():
        raise FacescanError(f"{option} {path} is a folder: give the path of a file to write, e.g. inside it")
    if path.exists() and not overwrite:
        raise FacescanError(f"{option} {path} exists: choose a new name or remove it first")
    _check_parent(path, option)
    return path


def check_output_dir(path: str | Path, option: str, *, must_be_empty: bool = False) -> Path:
    """`path` as a Path if a folder can be written there: not a file, inside a writable folder (or creatable)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FacescanError(f"{option} {path} is a file, not a folder: give a new folder name")
    if path.is_dir():
        if must_be_empty and any(path.iterdir()):
            raise FacescanError(f"{option} {path} exists and is not empty: choose a new folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise FacescanError(f"{option} {path}: permission denied: choose a folder you may write to")
        return path
    _check_parent(path, option)
    return path


def clean_partials(target: str | Path) -> list[Path]:
    """Remove what killed writes to `target` left beside it (`NAME.partial*`, `.NAME.partial-*`); returns them.

    Two runs writing the same target at once already conflict (the last rename wins),
    so a partial sibling found at the start of a write is a leftover, never a live one.
    """
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return []
    removed = []
    for pattern in (f"{target.name}.partial", f"{target.name}.partial.*", f"{target.stem}.partial{target.suffix}",
                    f".{target.name}.partial-*"):
        for leftover in parent.glob(_glob_escape(pattern)):
            if leftover in removed:
                continue
            if leftover.is_dir() and not leftover.is_symlink():
                shutil.rmtree(leftover, ignore_errors=True)
            else:
                leftover.unlink(missing_ok=True)
            removed.append(leftover)
    return removed


def _check_parent(path: Path, option: str) -> None:
    """Raise unless the nearest existing ancestor of `path` is a folder this user may create entries in."""
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise FacescanError(f"{option} {path}: {ancestor} is a file, not a folder: choose another path")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise FacescanError(f"{option} {path}: permission denied in {ancestor}: choose a folder you may write to")


def _glob_escape(pattern: str) -> str:
    """`pattern` with the glob characters of the target's own name taken literally (its '*' kept as a wildcard)."""
    return "".join(f"[{c}]" if c in "[]?" else c for c in pattern)
