"""Check the floors: the import contracts of pyproject.toml ([tool.importlinter]) on the package as installed.

The editable install maps each floor's folder into `facescan` through an import
hook that import-linter cannot walk, so this lays the package out as a wheel
would (every folder of `[tool.setuptools.package-dir]` copied to its dotted
place) in a temporary folder and runs `lint-imports` there. Exit status is
lint-imports': 0 when every contract is kept.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lay_out_package(destination: Path) -> None:
    """Copy every package of the package-dir mapping to its place under `destination`."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, folder in config["package-dir"].items():
        target = destination.joinpath(*package.split("."))
        target.mkdir(parents=True, exist_ok=True)
        for source in (ROOT / folder).glob("*.py"):
            shutil.copy2(source, target / source.name)


def lint(package_root: Path, **run_options) -> subprocess.CompletedProcess:
    """`lint-imports` with the project's contracts over the package laid out under `package_root`."""
    command = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
               "sys.exit(lint_imports_command())", str(ROOT / "pyproject.toml"), "--no-cache"]
    return subprocess.run(command, cwd=package_root, env={**os.environ, "PYTHONPATH": str(package_root)},
                          **run_options)


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="facescan-layers-") as tmp:
        lay_out_package(Path(tmp))
        return lint(Path(tmp)).returncode


if __name__ == "__main__":
    sys.exit(main())
