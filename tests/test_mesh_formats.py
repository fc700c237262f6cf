"""Mesh files in and out: every format round-trips a model-face scan, VRML's node syntax, point clouds, PLY headers."""

import numpy as np
import pytest
import trimesh

from facescan.errors import FacescanError
from facescan.geometry.measures import surface_area
from facescan.geometry.mesh_formats import export_mesh, mesh_point_cloud, read_mesh, read_vrml, write_mesh
from facescan.geometry.mesh_io import MAX_HEADER_LINE, read_ply, write_ply
from facescan.geometry.surface import RangeGrid, Surface


@pytest.fixture(scope="module")
def scan(model_scan):
    surface, _, _ = model_scan(seed=3)
    return surface


@pytest.mark.parametrize("extension", ["ply", "obj", "off", "glb", "wrl"])
def test_round_trip_keeps_vertices_and_triangles(scan, tmp_path, extension):
    path = write_mesh(scan, tmp_path / f"face.{extension}")
    back = read_mesh(path)
    assert back.n_vertices == scan.n_vertices
    np.testing.assert_array_equal(back.faces, scan.faces)
    # PLY and GLB store float32 (GLB in metres), the text formats 6 significant digits.
    np.testing.assert_allclose(back.vertices, scan.vertices, atol=0.05)
    assert back.meta["units"] == "mm" and back.meta["input_units"]["unit"] in ("mm", "m")


def test_stl_is_merged_back_into_a_connected_mesh(scan, tmp_path):
    back = read_mesh(write_mesh(scan, tmp_path / "face.stl"))
    used = np.unique(scan.faces)
    assert back.n_vertices == len(used)                      # STL repeats each vertex per triangle
    assert back.n_faces == scan.n_faces
    original = np.sort(np.round(scan.vertices[scan.faces], 2).reshape(-1, 9), axis=0)
    read = np.sort(np.round(back.vertices[back.faces], 2).reshape(-1, 9), axis=0)
    np.testing.assert_allclose(read, original, atol=0.02)


@pytest.mark.parametrize("extension", ["ply", "wrl", "glb"])
def test_albedo_survives_formats_that_hold_colour(scan, tmp_path, extension):
    back = read_mesh(write_mesh(scan, tmp_path / f"face.{extension}"))
    assert back.albedo is not None
    np.testing.assert_allclose(back.albedo, scan.albedo, atol=1 / 255 + 1e-6)


def test_vrml1_separator_transforms_and_polygons_are_fanned(tmp_path):
    path = tmp_path / "quad.wrl"
    path.write_text("""#VRML V1.0 ascii
Separator {
  Translation { translation 10 20 30 }
  Scale { scaleFactor 2 2 2 }
  Coordinate3 { point [ 0 0 0, 1 0 0, 1 1 0, 0 1 0 ] }
  IndexedFaceSet { coordIndex [ 0, 1, 2, 3, -1 ] }
}
Separator { Coordinate3 { point [ 5 5 5, 6 5 5, 5 6 5 ] } IndexedFaceSet { coordIndex [ 0 1 2 -1 ] } }
""")
    surface = read_vrml(path)
    np.testing.assert_allclose(surface.vertices[:4], [[10, 20, 30], [12, 20, 30], [12, 22, 30], [10, 22, 30]])
    np.testing.assert_allclose(surface.vertices[4:], [[5, 5, 5], [6, 5, 5], [5, 6, 5]])   # the Separator ended
    np.testing.assert_array_equal(surface.faces, [[0, 1, 2], [0, 2, 3], [4, 5, 6]])


def test_vrml2_nested_transforms_def_use_and_ccw(tmp_path):
    path = tmp_path / "nested.wrl"
    path.write_text("""#VRML V2.0 utf8
# a comment
Transform { translation 0 0 100
  children [
    Transform { rotation 0 0 1 1.5707963267948966
      children Shape { geometry IndexedFaceSet {
        coord DEF C Coordinate { point [ 1 0 0, 0 1 0, 0 0 1 ] } coordIndex [ 0 1 2 -1 ] } } }
    Shape { appearance Appearance { material Material { diffuseColor 1 0 0 } }
      geometry IndexedFaceSet { ccw FALSE coord USE C coordIndex [ 0 1 2 -1 ] } }
  ] }
ROUTE a.b TO c.d
""")
    surface = read_vrml(path)
    np.testing.assert_allclose(surface.vertices[:3], [[0, 1, 100], [-1, 0, 100], [0, 0, 101]], atol=1e-12)
    np.testing.assert_allclose(surface.vertices[3:], [[1, 0, 100], [0, 1, 100], [0, 0, 101]])
    np.testing.assert_array_equal(surface.faces, [[0, 1, 2], [3, 5, 4]])


def test_vrml_errors_name_the_problem(tmp_path):
    no_faces = tmp_path / "nofaces.wrl"
    no_faces.write_text("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0, 1 0 0 ] }"
                        " coordIndex [ ] } }\n")
    with pytest.raises(FacescanError, match="no faces"):
        read_mesh(no_faces)
    nothing = tmp_path / "nothing.wrl"
    nothing.write_text("#VRML V2.0 utf8\nViewpoint { position 0 0 10 }\n")
    with pytest.raises(FacescanError, match="no IndexedFaceSet"):
        read_vrml(nothing)
    broken = tmp_path / "broken.wrl"
    broken.write_text("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0\n")
    with pytest.raises(FacescanError, match="broken.wrl.*(never closed|ends inside)"):
        read_vrml(broken)
    bad_index = tmp_path / "index.wrl"
    bad_index.write_text("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0 ] }"
                         " coordIndex [ 0 1 2 -1 ] } }\n")
    with pytest.raises(FacescanError, match="refers to point 2"):
        read_vrml(bad_index)
    not_vrml = tmp_path / "plain.wrl"
    not_vrml.write_text("solid x\n")
    with pytest.raises(FacescanError, match="not a VRML file"):
        read_vrml(not_vrml)


def test_unknown_missing_and_truncated_files_are_refused(scan, tmp_path):
    with pytest.raises(FacescanError, match="unknown mesh format"):
        (tmp_path / "face.xyz").write_text("1 2 3\n")
        read_mesh(tmp_path / "face.xyz")
    with pytest.raises(FacescanError, match="does not exist"):
        read_mesh(tmp_path / "absent.obj")
    (tmp_path / "empty.obj").write_bytes(b"")
    with pytest.raises(FacescanError, match="empty"):
        read_mesh(tmp_path / "empty.obj")
    path = write_ply(scan, tmp_path / "face.ply")
    data = path.read_bytes()
    header_end = data.index(b"end_header") + len(b"end_header\n")
    (tmp_path / "cut.ply").write_bytes(data[:header_end + 100])
    with pytest.raises(FacescanError, match="cut.ply.*truncated"):
        read_mesh(tmp_path / "cut.ply")


def _vertices_only_ply(path, points):
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              "property float x", "property float y", "property float z", "end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode() + np.asarray(points, "<f4").tobytes())
    return path


def test_point_cloud_is_meshed_keeping_the_surface(scan, tmp_path):
    used = np.unique(scan.faces)
    cloud = _vertices_only_ply(tmp_path / "cloud.ply", scan.vertices[used])
    meshed = read_mesh(cloud)
    assert meshed.n_faces > 0 and "Delaunay" in meshed.meta["meshed_from"]
    area = surface_area(meshed.vertices, meshed.faces)
    assert abs(area - surface_area(scan.vertices, scan.faces)) / surface_area(scan.vertices, scan.faces) < 0.05


def test_organized_point_cloud_is_meshed_on_its_grid(tmp_path):
    rows, cols = 60, 80
    yy, xx = np.mgrid[0:rows, 0:cols].astype(float)
    grid = np.stack([xx * 1.5, yy * 1.5, 600.0 + 20 * np.exp(-((xx - 40) ** 2 + (yy - 30) ** 2) / 300.0)], -1)
    grid[10:14, 10:20] = np.nan                       # nothing measured there
    header = ["ply", "format binary_little_endian 1.0", f"obj_info num_cols {cols}", f"obj_info num_rows {rows}",
              f"element vertex {rows * cols}", "property float x", "property float y", "property float z",
              "end_header"]
    path = tmp_path / "organized.ply"
    path.write_bytes(("\n".join(header) + "\n").encode() + grid.reshape(-1, 3).astype("<f4").tobytes())
    meshed = read_mesh(path, units="mm")
    expected = RangeGrid(grid.astype(np.float32).astype(np.float64), np.isfinite(grid).all(2)).to_surface()
    assert meshed.meta["meshed_from"] == "organized point grid"
    np.testing.assert_array_equal(meshed.faces, expected.faces)


def test_sparse_point_cloud_is_refused(tmp_path):
    yy, xx = np.mgrid[0:40, 0:40].astype(float) * 6.0          # 6 mm apart
    points = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    with pytest.raises(FacescanError, match="too sparse"):
        read_mesh(_vertices_only_ply(tmp_path / "sparse.ply", points), units="mm")
    with pytest.raises(FacescanError, match="too sparse"):
        mesh_point_cloud(Surface(points[:500], np.zeros((0, 3))))


def test_ply_header_lines_stay_short_and_metadata_round_trips(scan, tmp_path):
    surface = scan.copy()
    surface.meta["notes"] = "x " * 2000 + "y" * 3000          # a header comment well past 1,024 characters
    path = write_ply(surface, tmp_path / "long.ply")
    data = path.read_bytes()
    lines = data[:data.index(b"end_header")].decode("ascii").splitlines()
    assert max(len(line) for line in lines) <= MAX_HEADER_LINE
    assert read_ply(path).meta == surface.meta
    loaded = trimesh.load(str(path), process=False)        # another reader agrees on the mesh
    assert len(loaded.vertices) == surface.n_vertices


def test_old_single_line_metadata_still_reads(tmp_path):
    header = ["ply", "format ascii 1.0", 'comment facescan {"frame": "camera", "subject": 4}',
              "element vertex 3", "property float x", "property float y", "property float z",
              "element face 1", "property list uchar int vertex_indices", "end_header", "0 0 0", "1 0 0", "0 1 0",
              "3 0 1 2"]
    (tmp_path / "old.ply").write_text("\n".join(header) + "\n")
    assert read_ply(tmp_path / "old.ply").meta == {"frame": "camera", "subject": 4, "source": str(tmp_path / "old.ply")}


def test_export_mesh_writes_a_canonical_form_any_viewer_opens(scan, tmp_path):
    from facescan.recognition.canonize import canonize

    form = canonize(scan, n_points=400)
    for extension in ("ply", "obj", "glb"):
        path = export_mesh(form, tmp_path / f"form.{extension}")
        loaded = trimesh.load(str(path), force="mesh", process=False)
        scale = 1000.0 if extension == "glb" else 1.0
        np.testing.assert_allclose(np.asarray(loaded.vertices) * scale, form.points, atol=1e-3)
        np.testing.assert_array_equal(loaded.faces, form.faces)


def test_export_refuses_four_dimensional_forms(tmp_path):
    class Form:
        space, points, faces = "s3", np.zeros((3, 4)), np.array([[0, 1, 2]])
    with pytest.raises(FacescanError, match="4-D points"):
        export_mesh(Form(), tmp_path / "form.ply")
    with pytest.raises(FacescanError, match="give a file name ending"):
        export_mesh(Surface(np.eye(3), [[0, 1, 2]]), tmp_path / "form.xyz")
