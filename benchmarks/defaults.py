"""Where the benchmarks read the standard dataset and write their outputs when not told otherwise.

The standard recognition dataset (db30: 30 subjects with 3 twin pairs, 26 expressions
each plus neutral, scanned by the virtual range scanner) is generated, not shipped:

    facescan sim dataset --subjects 30 --twins 3 --expressions 26 --seed 30 --out out/datasets/db30

It lives under the project's ``out/`` folder (git ignores it) unless the setting
``FACESCAN_BENCH_DATASET`` names another folder. Outputs (JSON, plots, caches)
default to ``out/bench/<benchmark>/``.
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATASET_SETTING = "FACESCAN_BENCH_DATASET"
GENERATE_COMMAND = ("facescan sim dataset --subjects 30 --twins 3 --expressions 26 --seed 30 "
                    "--out out/datasets/db30")


def standard_dataset() -> Path:
    """The standard dataset folder: ``$FACESCAN_BENCH_DATASET`` or ``out/datasets/db30``."""
    return Path(os.environ.get(DATASET_SETTING) or ROOT / "out" / "datasets" / "db30")


def require_dataset(folder) -> Path:
    """`folder` as a Path if it holds a dataset manifest; else exit with what to run."""
    folder = Path(folder)
    if not (folder / "manifest.json").is_file():
        raise SystemExit(f"no dataset at {folder} (no manifest.json). Generate the standard one with\n"
                         f"    {GENERATE_COMMAND}\n"
                         f"(from the project root), or point --dataset or {DATASET_SETTING} at another dataset folder.")
    return folder


def output_dir(benchmark: str) -> Path:
    """Default folder for one benchmark's outputs: ``out/bench/<benchmark>``."""
    return ROOT / "out" / "bench" / benchmark


def emit_json(doc: dict, out=None) -> str:
    """Print `doc` as indented JSON (every benchmark's output) and, with `out`, write the same text there."""
    import json

    text = json.dumps(doc, indent=1)
    print(text)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    return text
