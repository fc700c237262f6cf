"""The floors: the import contracts hold on the package as it installs, and they catch an upward import."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def check_layers():
    spec = importlib.util.spec_from_file_location("check_layers", ROOT / "scripts" / "check_layers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_contract_is_kept(check_layers, tmp_path):
    check_layers.lay_out_package(tmp_path)
    result = check_layers.lint(tmp_path, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "BROKEN" not in result.stdout


@pytest.mark.parametrize("importer, imported, contract", [
    ("geometry/surface.py", "facescan.recognition.mask", "Floors only look down"),
    ("recognition/mask.py", "facescan.acquisition.decoding", "Floors only look down"),
    ("recognition/geodesics.py", "facescan.recognition.canonize", "No import cycles"),
])
def test_an_upward_import_or_a_cycle_breaks_a_contract(check_layers, tmp_path, importer, imported, contract):
    check_layers.lay_out_package(tmp_path)
    module = tmp_path / "facescan" / importer
    module.write_text(module.read_text() + f"\nimport {imported}  # planted by the test\n")
    result = check_layers.lint(tmp_path, capture_output=True, text=True)
    assert result.returncode != 0
    assert f"{contract}" in result.stdout and "BROKEN" in result.stdout
