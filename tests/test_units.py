"""Length units of mesh files: read from the file's statement, else decided from the face's size; contradictions refused."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.geometry.mesh_formats import decide_units, mesh_extent, read_mesh, write_mesh
from facescan.geometry.surface import Surface


@pytest.fixture(scope="module")
def scan(model_scan):
    surface, _, _ = model_scan(seed=4)
    return surface


def _plain(surface):
    """The surface without albedo or metadata, as another tool would write it."""
    return Surface(surface.vertices, surface.faces, None, {})


@pytest.mark.parametrize("unit", ["mm", "cm", "m", "in"])
def test_units_are_decided_from_the_size_when_the_file_says_nothing(scan, tmp_path, unit):
    path = tmp_path / "face.off"                                   # OFF has no place for units
    write_mesh(_plain(scan), path, units=unit)
    text = path.read_text()
    assert "units" not in text
    back = read_mesh(path)
    assert back.meta["input_units"]["unit"] == unit and back.meta["input_units"]["decided_by"] == "size"
    np.testing.assert_allclose(back.vertices, scan.vertices, rtol=1e-5, atol=1e-3)


def test_the_files_own_statement_is_read(scan, tmp_path):
    path = write_mesh(_plain(scan), tmp_path / "face.obj", units="cm")
    assert path.read_text().startswith("# units cm")
    back = read_mesh(path)
    units = back.meta["input_units"]
    assert (units["unit"], units["decided_by"], units["stated"], units["scale_to_mm"]) == ("cm", "file", "cm", 10.0)
    np.testing.assert_allclose(back.vertices, scan.vertices, rtol=1e-5, atol=1e-3)
    ply = read_mesh(write_mesh(scan, tmp_path / "face.ply"))        # facescan's 'comment units mm'
    assert ply.meta["input_units"]["decided_by"] == "file" and ply.meta["input_units"]["unit"] == "mm"
    glb = read_mesh(write_mesh(scan, tmp_path / "face.glb"))        # glTF: metres by its specification
    assert glb.meta["input_units"]["unit"] == "m" and glb.meta["frame"] == "y-up"
    np.testing.assert_allclose(glb.vertices, scan.vertices, atol=1e-3)


def test_a_statement_contradicting_the_size_is_refused(scan, tmp_path):
    path = tmp_path / "wrong.obj"
    write_mesh(_plain(scan), path, units="mm")
    path.write_text(path.read_text().replace("# units mm", "# units m"))      # mm coordinates said to be metres
    with pytest.raises(FacescanError, match=r"wrong\.obj.*states its units as 'm'.*give --units mm"):
        read_mesh(path)
    # The caller's word overrides the statement (and is itself checked).
    assert read_mesh(path, units="mm").meta["input_units"]["decided_by"] == "argument"
    with pytest.raises(FacescanError, match="given as 'in'"):
        read_mesh(path, units="in")


def test_decide_units_reports_and_refuses():
    assert decide_units(0.22) == ("m", "size")
    assert decide_units(22.0) == ("cm", "size")
    assert decide_units(220.0) == ("mm", "size")
    assert decide_units(220.0, "mm") == ("mm", "file")
    assert decide_units(0.22, "mm", "m") == ("m", "argument")
    with pytest.raises(FacescanError, match="no unit"):
        decide_units(1e7)
    with pytest.raises(FacescanError, match="unknown units"):
        read_mesh("face.obj", units="furlong")


def test_extent_does_not_depend_on_orientation(scan):
    from scipy.spatial.transform import Rotation

    rotated = scan.vertices @ Rotation.random(random_state=3).as_matrix().T
    assert mesh_extent(rotated) == pytest.approx(mesh_extent(scan.vertices), rel=0.02)
