"""Model files: loading, cleaning and validation (each failure a clear error naming the file), saving."""

import struct

import numpy as np
import pytest
import trimesh

from recon.mesh import SurfaceMesh
from sessions.models import (
    MeshRepairs, ModelFileError, clean_faces, load_mesh, load_mesh_with_repairs, mesh_info, read_vertex_scalars,
    save_mesh,
)


def _sphere(radius=20.0, subdivisions=2) -> SurfaceMesh:
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return SurfaceMesh(tm.vertices, tm.faces, name="ball")


def _box_stl(path, extents=(10.0, 20.0, 30.0), inward=False):
    tm = trimesh.creation.box(extents=extents)
    if inward:
        tm.invert()
    tm.export(path)
    return path


def _write_obj(path, vertices, faces):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, dtype=float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _assert_names_file(excinfo, path):
    assert str(path) in str(excinfo.value)


# -- loading good files ------------------------------------------------------------------


def test_stl_vertices_are_merged_and_the_box_is_closed(tmp_path):
    mesh, repairs = load_mesh_with_repairs(_box_stl(tmp_path / "box.stl"))
    assert mesh.n_vertices == 8 and mesh.n_faces == 12
    assert repairs.merged_vertices == 28
    assert mesh.is_closed
    assert mesh.volume_mm3 == pytest.approx(6000.0)
    assert mesh.name == "box"


def test_inward_wound_closed_mesh_is_flipped_and_recorded(tmp_path):
    mesh, repairs = load_mesh_with_repairs(_box_stl(tmp_path / "inward.stl", inward=True), require_closed=True)
    assert repairs.flipped
    assert mesh.volume_mm3 == pytest.approx(6000.0)
    normals = mesh.face_normals
    outward = np.einsum("ij,ij->i", normals, mesh.face_centroids - mesh.vertices.mean(axis=0))
    assert np.all(outward > 0)


def test_outward_mesh_is_not_flipped(tmp_path):
    _, repairs = load_mesh_with_repairs(_box_stl(tmp_path / "box.stl"))
    assert not repairs.flipped


def test_name_and_kind_arguments(tmp_path):
    path = _box_stl(tmp_path / "box.stl")
    assert load_mesh(path, name="tray").name == "tray"
    with pytest.raises(ValueError, match="kind"):
        load_mesh(path, kind="banana")


def test_degenerate_and_duplicate_faces_are_dropped(tmp_path):
    sphere = _sphere()
    f = sphere.faces
    extra = np.array([[f[0, 0], f[0, 0], f[0, 1]], f[5], f[7][[1, 2, 0]]])  # degenerate, duplicate, rotated duplicate
    path = _write_obj(tmp_path / "dups.obj", sphere.vertices, np.vstack([f, extra]))
    mesh, repairs = load_mesh_with_repairs(path, require_closed=True)
    assert repairs.degenerate_faces == 1
    assert repairs.duplicate_faces == 2
    assert mesh.n_faces == sphere.n_faces
    assert mesh.volume_mm3 == pytest.approx(sphere.volume_mm3)


def test_a_cancelling_face_pair_is_removed_and_the_surface_stays_closed(tmp_path):
    """Like the population tibia: a triangle and its reverse (a zero-volume fin) inside a closed mesh."""
    sphere = _sphere()
    # a pocket: a new vertex just off the surface, joined to an edge by two opposite triangles
    a, b = sphere.faces[0, :2]
    apex = len(sphere.vertices)
    v = np.vstack([sphere.vertices, sphere.vertices[[a, b]].mean(axis=0) * 1.1])
    faces = np.vstack([sphere.faces, [[a, b, apex], [b, a, apex]]])
    assert not SurfaceMesh(v, faces).is_closed
    mesh, repairs = load_mesh_with_repairs(_write_obj(tmp_path / "fin.obj", v, faces), require_closed=True)
    assert repairs.duplicate_faces == 2
    assert mesh.is_closed and mesh.n_faces == sphere.n_faces


def test_clean_faces_keeps_majority_winding_and_order():
    faces = np.array([[0, 1, 2], [1, 0, 3], [2, 1, 0], [0, 1, 2], [1, 2, 0], [4, 4, 5]])
    out, n_degenerate, n_duplicate = clean_faces(faces)
    # group {0,1,2}: windings +1, -1, +1, +1 -> net +2, keep the first agreeing face
    assert out.tolist() == [[0, 1, 2], [1, 0, 3]]
    assert (n_degenerate, n_duplicate) == (1, 3)
    assert out.dtype == np.int32


def test_inconsistent_winding_is_fixed(tmp_path):
    sphere = _sphere()
    faces = sphere.faces.copy()
    faces[3] = faces[3][::-1]
    mesh, repairs = load_mesh_with_repairs(_write_obj(tmp_path / "wound.obj", sphere.vertices, faces))
    assert repairs.winding_fixed
    assert mesh.is_closed
    assert mesh.volume_mm3 == pytest.approx(sphere.volume_mm3)


def test_open_mesh_loads_unless_closed_is_required(tmp_path):
    sphere = _sphere()
    path = _write_obj(tmp_path / "open.obj", sphere.vertices, sphere.faces[2:])
    mesh = load_mesh(path)
    assert not mesh.is_closed
    with pytest.raises(ModelFileError, match=r"not closed: \d+ open edges") as excinfo:
        load_mesh(path, require_closed=True)
    _assert_names_file(excinfo, path)
    assert f"{mesh.n_open_edges} open edges" in str(excinfo.value)


# -- bad files ----------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "nothing.stl"
    with pytest.raises(ModelFileError, match="no such file") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


def test_directory(tmp_path):
    with pytest.raises(ModelFileError, match="directory"):
        load_mesh(tmp_path)


def test_unknown_suffix(tmp_path):
    path = tmp_path / "model.xyz"
    path.write_text("1 2 3\n")
    with pytest.raises(ModelFileError, match="not a mesh format") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj", ".off"])
def test_empty_file(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(b"")
    with pytest.raises(ModelFileError, match="empty") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


def test_garbage_bytes_with_stl_suffix(tmp_path):
    path = tmp_path / "garbage.stl"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    with pytest.raises(ModelFileError, match="STL") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


def test_garbage_bytes_with_ply_suffix(tmp_path):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"\x00\x01garbage" * 50)
    with pytest.raises(ModelFileError, match="PLY") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


@pytest.mark.parametrize("keep", [84, 84 + 50 * 5, -30])
def test_truncated_binary_stl(tmp_path, keep):
    data = _box_stl(tmp_path / "box.stl").read_bytes()
    path = tmp_path / "truncated.stl"
    path.write_bytes(data[:keep])
    with pytest.raises(ModelFileError, match="truncated binary STL") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)
    assert "12 triangles" in str(excinfo.value)


def test_stl_header_only_zero_triangles(tmp_path):
    path = tmp_path / "zero.stl"
    path.write_bytes(b"\0" * 80 + struct.pack("<I", 0))
    with pytest.raises(ModelFileError, match="no faces"):
        load_mesh(path)


def test_obj_without_faces(tmp_path):
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ModelFileError, match="no faces") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


def test_nan_vertex(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv 10 0 0\nv nan 10 0\nv 0 0 10\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    with pytest.raises(ModelFileError, match="non-finite") as excinfo:
        load_mesh(path)
    _assert_names_file(excinfo, path)


def test_bone_in_metres_is_refused_as_wrong_units(tmp_path):
    path = _box_stl(tmp_path / "femur_m.stl", extents=(0.05, 0.2, 0.05))  # a 0.2 m bone
    with pytest.raises(ModelFileError, match=r"under 5 mm.*wrong units \(expected mm\)") as excinfo:
        load_mesh(path, kind="bone")
    _assert_names_file(excinfo, path)
    assert load_mesh(path, kind="other").extent_mm < 1  # no size check for "other"


def test_huge_implant_is_refused_as_wrong_units(tmp_path):
    path = _box_stl(tmp_path / "implant_um.stl", extents=(800.0, 600.0, 700.0))
    with pytest.raises(ModelFileError, match=r"over 1000 mm.*wrong units"):
        load_mesh(path, kind="implant")


# -- saving and round trips -------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_round_trip_keeps_vertices_and_faces_exactly(tmp_path, suffix):
    mesh = _sphere()
    mesh = mesh.transformed(np.array([[1, 0, 0, 0.123456789], [0, 1, 0, -7.1], [0, 0, 1, 1e-3], [0, 0, 0, 1]]))
    back = load_mesh(save_mesh(tmp_path / f"ball{suffix}", mesh))
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)


def test_stl_round_trip_keeps_the_triangles(tmp_path):
    mesh = _sphere()
    back = load_mesh(save_mesh(tmp_path / "ball.stl", mesh), require_closed=True)
    assert (back.n_vertices, back.n_faces) == (mesh.n_vertices, mesh.n_faces)
    # STL has no shared vertices: compare the triangles' corner coordinates (float32 in the file)
    np.testing.assert_allclose(back.vertices[back.faces], mesh.vertices[mesh.faces], atol=1e-5)


def test_ply_scalars_read_back(tmp_path):
    mesh = _sphere()
    distance = np.linalg.norm(mesh.vertices, axis=1) - 20.0
    label = (np.arange(mesh.n_vertices) % 5).astype(np.int32)
    inside = distance < 0
    path = save_mesh(tmp_path / "map.ply", mesh, {"distance_mm": distance, "label": label, "inside": inside})
    scalars = read_vertex_scalars(path)
    assert set(scalars) == {"distance_mm", "label", "inside"}
    np.testing.assert_array_equal(scalars["distance_mm"], distance)
    np.testing.assert_array_equal(scalars["label"], label)
    np.testing.assert_array_equal(scalars["inside"], inside.astype(np.uint8))
    back = load_mesh(path)  # the scalars do not disturb the geometry
    np.testing.assert_array_equal(back.vertices, mesh.vertices)


def test_ascii_ply_scalars(tmp_path):
    path = tmp_path / "ascii.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "property float quality\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 1.5\n10 0 0 2\n0 10 0 3\n0 0 10 4\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    )
    np.testing.assert_allclose(read_vertex_scalars(path)["quality"], [1.5, 2, 3, 4])
    assert load_mesh(path, require_closed=True).volume_mm3 > 0


def test_vtk_has_points_faces_and_point_data(tmp_path):
    mesh = _sphere()
    distance = np.linalg.norm(mesh.vertices, axis=1)
    path = save_mesh(tmp_path / "map.vtk", mesh, {"distance_mm": distance})
    text = path.read_text()
    assert text.startswith("# vtk DataFile Version")
    assert f"POINTS {mesh.n_vertices} double" in text
    assert f"POLYGONS {mesh.n_faces} {4 * mesh.n_faces}" in text
    assert f"POINT_DATA {mesh.n_vertices}" in text and "SCALARS distance_mm double 1" in text
    pv = pytest.importorskip("pyvista")
    poly = pv.read(path)
    np.testing.assert_allclose(poly.points, mesh.vertices)
    np.testing.assert_array_equal(poly.faces.reshape(-1, 4)[:, 1:], mesh.faces)
    np.testing.assert_allclose(poly.point_data["distance_mm"], distance)


def test_save_refuses_scalars_where_they_cannot_go(tmp_path):
    mesh = _sphere()
    with pytest.raises(ValueError, match="cannot hold per-vertex scalars"):
        save_mesh(tmp_path / "a.stl", mesh, {"d": np.zeros(mesh.n_vertices)})
    with pytest.raises(ValueError, match="shape"):
        save_mesh(tmp_path / "a.ply", mesh, {"d": np.zeros(3)})
    with pytest.raises(ValueError, match="spaces"):
        save_mesh(tmp_path / "a.ply", mesh, {"bad name": np.zeros(mesh.n_vertices)})
    with pytest.raises(ValueError, match="cannot write"):
        save_mesh(tmp_path / "a.3mf", mesh)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_save_creates_folders_and_leaves_no_temporary_files(tmp_path):
    path = save_mesh(tmp_path / "deep" / "er" / "ball.ply", _sphere())
    assert [p.name for p in path.parent.iterdir()] == ["ball.ply"]


def test_mesh_info(tmp_path):
    info = mesh_info(_box_stl(tmp_path / "box.stl", inward=True))
    assert info["vertices"] == 8 and info["faces"] == 12
    assert info["closed"] is True and info["open_edges"] == 0
    assert info["volume_mm3"] == pytest.approx(6000.0)
    np.testing.assert_allclose(info["bounding_box_mm"], [[-5, -10, -15], [5, 10, 15]])
    assert info["units_guess"] == "mm"
    assert info["repairs"]["flipped"] is True
    assert "kind" not in info  # sessions.info adds its own "kind"
    metres = mesh_info(_box_stl(tmp_path / "m.stl", extents=(0.05, 0.2, 0.05)))
    assert metres["units_guess"].startswith("m?")


def test_mesh_info_reports_unreadable_files(tmp_path):
    path = tmp_path / "bad.stl"
    path.write_bytes(b"solid nothing here")
    with pytest.raises(ModelFileError):
        mesh_info(path)


def test_repairs_record_defaults_to_nothing():
    assert MeshRepairs().as_dict() == {"merged_vertices": 0, "degenerate_faces": 0, "duplicate_faces": 0,
                                       "winding_fixed": False, "flipped": False}


# -- the real implant models -------------------------------------------------------------------


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["KR_right_7_fem.stl", "KR_right_6_tib.stl"])
def test_real_kneel1_implants_are_closed_and_flipped_outward(shared_data, name):
    path = shared_data / "jointtrack-kneel1" / "models" / name
    mesh, repairs = load_mesh_with_repairs(path, require_closed=True, kind="implant")
    assert repairs.flipped  # the JointTrack STLs are wound inward
    assert mesh.volume_mm3 > 1e4
    assert 50 < mesh.extent_mm < 200
    assert repairs.merged_vertices > mesh.n_vertices  # STL corners were not shared


@pytest.mark.realdata
def test_real_biplane_femoral_component_is_open(shared_data):
    path = shared_data / "jointtrack-subject0-biplane" / "models" / "femur0.stl"
    mesh = load_mesh(path, kind="implant")
    assert mesh.n_faces == 73119 and not mesh.is_closed
    with pytest.raises(ModelFileError, match="not closed") as excinfo:
        load_mesh(path, require_closed=True, kind="implant")
    _assert_names_file(excinfo, path)
    assert f"{mesh.n_open_edges} open edges" in str(excinfo.value)


@pytest.mark.realdata
def test_real_biplane_tibial_tray_is_closed(shared_data):
    mesh = load_mesh(shared_data / "jointtrack-subject0-biplane" / "models" / "tibia0.stl",
                     require_closed=True, kind="implant")
    assert mesh.volume_mm3 > 0
