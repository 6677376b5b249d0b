import numpy as np
import pytest
import torch
import trimesh

from deformable.io import MeshFileError, load_mesh, load_mesh_with_sphere, merge_by_position, obj_corner_uvs, save_obj
from deformable.template import icosphere
from deformable.uv import sphere_to_uv


def _mesh():
    v, f = icosphere(2)
    return v * np.array([0.5, 1.3, 0.8]) + np.array([0.1, -0.2, 0.3]), f, v


def test_untextured_round_trip_is_exact(tmp_path):
    v, f, _ = _mesh()
    v = v + np.random.default_rng(0).normal(scale=1e-3, size=v.shape)  # full float64 digits
    save_obj(tmp_path / "m.obj", v, f)
    v2, f2 = load_mesh(tmp_path / "m.obj")
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    assert v2.dtype == np.float64 and f2.dtype == np.int64


def test_textured_obj_loads_in_trimesh_with_texture(tmp_path):
    v, f, s = _mesh()
    tex = np.random.default_rng(1).random((32, 64, 3))
    save_obj(tmp_path / "t.obj", v, f, texture=tex, sphere=s)
    assert (tmp_path / "t.mtl").exists() and (tmp_path / "t.png").exists()
    m = trimesh.load(tmp_path / "t.obj", process=False)
    assert isinstance(m.visual, trimesh.visual.TextureVisuals)
    assert m.visual.uv is not None and m.visual.uv.shape == (len(m.vertices), 2)
    img = np.asarray(m.visual.material.image.convert("RGB"))
    np.testing.assert_array_equal(img, (tex * 255 + 0.5).astype(np.uint8))
    # seam copies are merged back: same geometry, face by face
    v2, f2 = load_mesh(tmp_path / "t.obj")
    assert v2.shape == v.shape and f2.shape == f.shape
    np.testing.assert_allclose(np.sort(v2[f2].reshape(len(f2), -1), 0), np.sort(v[f].reshape(len(f), -1), 0),
                               atol=1e-15)


def test_corner_uvs_follow_the_spherical_map_and_unwrap_the_seam():
    v, f, s = _mesh()
    vt, fvt = obj_corner_uvs(s, f)
    cu = vt[fvt, 0]
    # every face spans less than half the texture width: seam faces are unwrapped, none stretched across
    assert (cu.max(1) - cu.min(1)).max() < 0.5
    # corners away from poles and seam get exactly the map's UV, converted to the OBJ convention
    uv = sphere_to_uv(torch.from_numpy(s)).numpy()
    expect = np.stack(((uv[:, 0] + 1) / 2, (1 - uv[:, 1]) / 2), 1)
    eu = expect[f, 0]
    pole = np.hypot(s[:, 0], s[:, 1]) < 1e-9
    polar = pole[f].any(1)
    seam = ((eu.max(1) - eu.min(1)) > 0.5) & ~polar
    assert seam.sum() > 0 and (cu[seam] >= 1.0).any(1).all()
    ok = ~seam & ~polar
    np.testing.assert_allclose(vt[fvt[ok]], expect[f[ok]], atol=1e-11)
    # seam corners are the same texture point one period on
    np.testing.assert_allclose(np.mod(vt[fvt[seam], 0], 1.0), np.mod(expect[f[seam], 0], 1.0), atol=1e-11)


def test_a_scene_is_concatenated(tmp_path):
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(1)
    b.apply_translation([3, 0, 0])
    path = tmp_path / "s.glb"
    trimesh.Scene([a, b]).export(path)
    v, f = load_mesh(path)
    assert v.shape[0] == len(a.vertices) + len(b.vertices)
    assert f.shape[0] == len(a.faces) + len(b.faces)


def test_duplicated_vertices_are_merged_and_degenerate_faces_dropped():
    v, f = icosphere(1)
    vv = np.concatenate((v, v[:5]))  # copies, as a UV seam makes them
    ff = f.copy()
    for i in range(5):
        ff[ff == i] = v.shape[0] + i if i % 2 else i
    ff = np.concatenate((ff, [[0, 0, 1]]))
    v2, f2 = merge_by_position(vv, ff)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.obj", None, "no such file"),
        ("garbage.ply", b"\x00\x01 this is not a mesh", "cannot be read"),
        ("empty.obj", b"", "empty"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\n", ""),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
    ],
)
def test_bad_files_raise_a_clear_error_naming_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(MeshFileError) as e:
        load_mesh(path)
    assert name in str(e.value) and message in str(e.value)


def test_save_obj_checks_its_input(tmp_path):
    v, f, _ = _mesh()
    with pytest.raises(ValueError):
        save_obj(tmp_path / "x.obj", v[:, :2], f)
    with pytest.raises(ValueError):
        save_obj(tmp_path / "x.obj", v, f + 1000)
    with pytest.raises(ValueError):
        save_obj(tmp_path / "x.obj", v, f, texture=np.zeros((4, 8)))


def test_spherical_uv_map_survives_a_file(tmp_path):
    v, f, s = _mesh()
    save_obj(tmp_path / "t.obj", v, f, texture=np.full((8, 16, 3), 0.25), sphere=s)
    v2, f2, s2 = load_mesh_with_sphere(tmp_path / "t.obj")
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    save_obj(tmp_path / "plain.obj", v, f)
    assert load_mesh_with_sphere(tmp_path / "plain.obj")[2] is None
    # seam copies whose texture coordinates disagree (a chart unwrap) are not a spherical map
    (tmp_path / "charts.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0.1 0.1\nvt 0.2 0.1\nvt 0.1 0.2\nvt 0.7 0.7\nvt 0.9 0.7\n"
        "f 1/1 2/2 3/3\nf 2/4 4/5 3/3\n")
    assert load_mesh_with_sphere(tmp_path / "charts.obj")[2] is None
