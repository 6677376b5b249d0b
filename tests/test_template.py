import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

import deformable.template as template_module
from deformable.io import save_obj
from deformable.symmetry import find_symmetry
from deformable.template import (
    Template,
    TemplateError,
    homogenise,
    icosphere,
    load_template,
    _signed_volume,
    mesh_stats,
    mirror_weld,
    shrink_wrap,
)
from fitter.synthetic.category_suite import find_data_dir


def _symmetric_blob(k=2):
    """A closed genus-0 mesh, exactly symmetric about x = 0 but not an ellipsoid (x is odd in the deformation)."""
    v, f = icosphere(k)
    x, y, z = v.T
    w = np.stack((0.6 * x * (1 + 0.2 * y), 1.5 * y + 0.3 * x * x, 0.8 * z + 0.15 * np.cos(3 * y)), 1)
    return w, f


def _check_template(t: Template, extent=2.0):
    st = mesh_stats(t.verts, t.faces)
    assert st["watertight"] and st["consistent"] and st["euler"] == 2 and st["components"] == 1
    assert st["volume"] > 0
    s = t.symmetry
    assert s.max_asymmetry(t.verts) == 0.0 and np.all(t.verts[s.plane, s.axis] == 0)
    assert s.max_asymmetry(t.sphere) < 1e-15
    np.testing.assert_allclose(np.linalg.norm(t.sphere, axis=1), 1.0, atol=1e-12)
    if extent is not None:
        assert abs(np.ptp(t.verts, axis=0).max() - extent) < 1e-12
    off = [a for a in range(3) if a != s.axis]
    np.testing.assert_allclose(t.verts[:, off].mean(0), 0.0, atol=1e-12)
    assert t.verts.dtype == np.float64 and t.faces.dtype == np.int64
    np.testing.assert_array_equal(s.to_full(torch.from_numpy(t.free_verts())).numpy(), t.verts)
    return st


@pytest.mark.parametrize("k", [0, 1, 3])
def test_icosphere_counts_and_exact_symmetry(k):
    v, f = icosphere(k)
    assert v.shape == (10 * 4 ** k + 2, 3) and f.shape == (20 * 4 ** k, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
    st = mesh_stats(v, f)
    assert st["watertight"] and st["consistent"] and st["euler"] == 2 and st["volume"] > 0
    for axis in range(3):
        assert find_symmetry(v, axis=axis, tol=0.0, faces=f, require_topology=True) is not None


def test_symmetric_file_is_kept_centred_scaled_and_recoverable(tmp_path):
    w, f = _symmetric_blob()
    shift, s0 = np.array([0.3, -1.0, 2.0]), 5.0
    file_v = w * s0 + shift
    save_obj(tmp_path / "blob.obj", file_v, f)
    t = load_template(tmp_path / "blob.obj")
    assert not t.homogenised and t.shrinkwrap is None
    assert t.verts.shape == w.shape and t.source.endswith("blob.obj")
    _check_template(t)
    # the recorded transform maps the file's vertices onto the template
    np.testing.assert_allclose(t.scale * (file_v - t.centre), t.verts, atol=1e-12)
    assert abs(t.centre[0] - 0.3) < 1e-12
    assert abs(t.scale - 2.0 / np.ptp(file_v, axis=0).max()) < 1e-12
    # extent=None keeps the file's scale
    t2 = load_template(tmp_path / "blob.obj", extent=None)
    assert t2.scale == 1.0 and abs(np.ptp(t2.verts, axis=0).max() - np.ptp(file_v, axis=0).max()) < 1e-12
    # the sphere of a kept mesh is the normalised vertex directions (docs/conventions.md#uv-map)
    np.testing.assert_allclose(t.sphere, t.verts / np.linalg.norm(t.verts, axis=1, keepdims=True), atol=1e-15)


def test_uv_seams_are_merged_and_inverted_faces_reoriented(tmp_path):
    w, f = _symmetric_blob()
    save_obj(tmp_path / "tex.obj", w, f[:, ::-1], texture=np.full((8, 16, 3), 0.5),
             sphere=w / np.linalg.norm(w, axis=1, keepdims=True))
    assert len(trimesh.load(tmp_path / "tex.obj", process=False).vertices) > w.shape[0]  # split at the seam
    t = load_template(tmp_path / "tex.obj")
    assert not t.homogenised and t.n_verts == w.shape[0]
    _check_template(t)
    assert any("flipped" in n for n in t.notes)


def test_nearly_symmetric_file_is_snapped_exactly(tmp_path):
    w, f = _symmetric_blob()
    noisy = w + np.random.default_rng(0).normal(scale=2e-3, size=w.shape)
    save_obj(tmp_path / "noisy.obj", noisy, f)
    t = load_template(tmp_path / "noisy.obj")
    assert not t.homogenised
    _check_template(t)
    assert np.abs(t.verts - t.scale * (noisy - t.centre)).max() < 0.02


def _distance_to(points, verts, faces):
    return trimesh.proximity.closest_point(trimesh.Trimesh(verts, faces, process=False), points)[1]


def test_shrink_wrap_of_an_ellipsoid_is_close_and_even():
    v, f = icosphere(4)
    v = v * np.array([0.7, 1.6, 0.5])
    r = shrink_wrap(v, f, subdivisions=3)
    st = mesh_stats(r.verts, r.faces)
    assert st["watertight"] and st["consistent"] and st["euler"] == 2 and st["volume"] > 0
    assert r.symmetry.max_asymmetry(r.verts) == 0.0
    ext = 3.2
    d = _distance_to(r.verts, v, f)
    assert d.mean() < 0.002 * ext and d.max() < 0.01 * ext
    assert abs(r.mean_dist - d.mean()) < 1e-3 and r.max_dist < 0.01 * ext
    assert r.max_dist_back < 0.02 * ext
    assert r.area_cv < 0.5, r.area_cv  # the icosphere itself has 0.12; an elongated wrap must stay even
    np.testing.assert_allclose(np.linalg.norm(r.sphere, axis=1), 1.0, atol=1e-15)
    # homogenise is the tuple form
    hv, hf, hs = homogenise(v, f, subdivisions=1)
    assert hv.shape == (42, 3) and hf.shape == (80, 3) and hs.shape == (42, 3)


def test_genus_one_input_becomes_a_genus_zero_wrap(tmp_path):
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=48, minor_sections=16)
    st0 = mesh_stats(np.asarray(torus.vertices), np.asarray(torus.faces))
    assert st0["euler"] == 0
    torus.export(tmp_path / "torus.ply")
    t = load_template(tmp_path / "torus.ply", subdivisions=2)
    assert t.homogenised and t.n_verts == 162
    _check_template(t)
    assert "not a closed genus-0 surface" in t.notes[-1]


@pytest.mark.parametrize("case", ["open", "asymmetric", "dense", "always"])
def test_homogenise_triggers(tmp_path, case):
    w, f = _symmetric_blob()
    kw = {"subdivisions": 2}
    if case == "open":
        f = f[1:]
    elif case == "asymmetric":
        w = w.copy()
        w[w[:, 0] > 0.3] += np.array([0.0, 0.08, 0.0])  # the left half slides towards the tail
    elif case == "dense":
        kw["max_verts"] = 100
    else:
        kw["homogenise"] = "always"
    save_obj(tmp_path / f"{case}.obj", w, f)
    t = load_template(tmp_path / f"{case}.obj", **kw)
    if case == "asymmetric":  # closed genus 0 without a pairing: one half reflected, not a wrap
        assert t.homogenised and t.shrinkwrap is None and "mirror-welded" in t.notes[-1]
    else:
        assert t.homogenised and t.n_verts == 162 and t.shrinkwrap is not None
    _check_template(t)
    # close to the file's surface, in the template's units
    fv = t.scale * (w - t.centre)
    d = _distance_to(t.verts, fv, f)
    assert d.mean() < 0.02 and d.max() < 0.15


def test_saved_template_round_trips_with_its_uv_map(tmp_path):
    w, f = _symmetric_blob()
    save_obj(tmp_path / "a.obj", w, f)
    t = load_template(tmp_path / "a.obj", homogenise="always", subdivisions=2)
    # the wrap's sphere is the icosphere, not the vertex directions: only the file's vt can carry it
    assert np.abs(t.sphere - t.verts / np.linalg.norm(t.verts, axis=1, keepdims=True)).max() > 0.01
    save_obj(tmp_path / "t.obj", t.verts, t.faces, texture=np.full((16, 32, 3), 0.5), sphere=t.sphere)
    t2 = load_template(tmp_path / "t.obj", homogenise="never")
    assert not t2.homogenised and any("read from the file" in n for n in t2.notes)
    np.testing.assert_allclose(t2.verts, t.verts, atol=1e-12)
    np.testing.assert_allclose(t2.sphere, t.sphere, atol=1e-9)
    _check_template(t2)
    # texture coordinates that are not a spherical map (here: a chart layout) are ignored
    tm = trimesh.Trimesh(t.verts, t.faces, process=False)
    tm.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).random((t.n_verts, 2)))
    tm.export(tmp_path / "charts.obj")
    t3 = load_template(tmp_path / "charts.obj", homogenise="never")
    np.testing.assert_allclose(t3.sphere, t3.verts / np.linalg.norm(t3.verts, axis=1, keepdims=True), atol=1e-15)


def test_never_refuses_what_it_cannot_keep(tmp_path):
    w, f = _symmetric_blob()
    save_obj(tmp_path / "open.obj", w, f[1:])
    with pytest.raises(TemplateError, match="open.obj.*not a closed genus-0"):
        load_template(tmp_path / "open.obj", homogenise="never")
    save_obj(tmp_path / "dense.obj", w, f)
    t = load_template(tmp_path / "dense.obj", homogenise="never", max_verts=10)
    assert not t.homogenised and t.n_verts == w.shape[0]


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.obj", None, "no such file"),
        ("garbage.off", b"OFF\nthis is not an off file\n", "cannot be read as a mesh"),
        ("empty.obj", b"", "empty"),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
    ],
)
def test_bad_template_files_fail_before_any_work(tmp_path, monkeypatch, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)

    def work(*args, **kwargs):
        raise AssertionError("load_template started on the mesh before refusing the file")

    # the first step after reading the file: a bad file is refused before it
    monkeypatch.setattr(template_module, "mesh_stats", work)
    with pytest.raises(TemplateError) as e:
        load_template(path)
    assert name in str(e.value) and message in str(e.value)


def test_bad_arguments_are_refused(tmp_path):
    w, f = _symmetric_blob(1)
    save_obj(tmp_path / "b.obj", w, f)
    for kw in ({"homogenise": "sometimes"}, {"axis": 3}, {"extent": -1.0}, {"subdivisions": 9}):
        with pytest.raises(TemplateError, match="b.obj"):
            load_template(tmp_path / "b.obj", **kw)


def test_other_mirror_axis(tmp_path):
    w, f = _symmetric_blob()
    w = w[:, [1, 2, 0]]  # now symmetric about z = 0
    save_obj(tmp_path / "z.obj", w, f)
    t = load_template(tmp_path / "z.obj", axis=2)
    assert not t.homogenised and t.symmetry.axis == 2
    _check_template(t)
    with pytest.warns(UserWarning, match="pass axis=2"):
        assert load_template(tmp_path / "z.obj", axis=0, subdivisions=1).homogenised


# parametrised at collection time, so the folder is looked up here rather than through the shared_data fixture
_DATA = find_data_dir()
REAL = sorted(p.name for p in (_DATA / "templates").iterdir()) if _DATA is not None else []


@pytest.mark.skipif(not REAL, reason="third-party templates absent (../shared/data/templates)")
@pytest.mark.parametrize("name", REAL)
def test_real_templates_load(name, need_data):
    # the boot's left-right axis is z; loaded about x it still homogenises (into the x-symmetric wrap nearest
    # to it) and says which axis it should have been. How long each takes: bench/templates.py.
    expect_warning = name == "boot_genus12.obj"
    if expect_warning:
        with pytest.warns(UserWarning, match="axis=2"):
            t = load_template(need_data("templates", name))
    else:
        t = load_template(need_data("templates", name))
    msg = _report(name, t)
    assert t.n_verts <= 3000
    if t.shrinkwrap is not None:
        assert t.n_verts == 642
        if not expect_warning:
            _check_wrap_quality(t, msg)
    elif t.homogenised:  # mirror-welded: one half of the file's own mesh, reflected
        assert "mirror-welded" in t.notes[-1] and t.n_verts < 1.2 * 642
    print(msg)
    if name == "bird_ucmr555.obj":
        assert not t.homogenised and t.n_verts == 555
        # its texture coordinates are a chart unwrap, not a spherical map: the vertex directions are used
        np.testing.assert_allclose(t.sphere, t.verts / np.linalg.norm(t.verts, axis=1, keepdims=True), atol=1e-15)
    if name == "boot_genus12.obj":  # genus 12: wrapped
        assert t.shrinkwrap is not None
    if name.startswith("csm_") or name in ("car_ners_642.obj", "penguin.obj"):  # closed genus 0, no pairing: welded
        assert t.homogenised and t.shrinkwrap is None
    if name == "penguin.obj":  # 3362 vertices: decimated first
        assert "decimated to 1280 faces" in t.notes[-1]


def _report(name, t):
    st = _check_template(t)
    msg = f"{name}: {t.n_verts} V / {t.n_faces} F, homogenised={t.homogenised}, area CV {st['area_cv']:.3f}"
    if t.shrinkwrap is not None:
        w, rel = t.shrinkwrap, t.scale / 2.0  # distances as fractions of the template's extent
        msg += (f", dist to file surface mean {w.mean_dist * rel:.4f} max {w.max_dist * rel:.4f}, back mean "
                f"{w.mean_dist_back * rel:.4f} max {w.max_dist_back * rel:.4f} (x extent)")
    return msg


def _check_wrap_quality(t, msg):
    w, rel = t.shrinkwrap, t.scale / 2.0
    assert w.mean_dist * rel < 0.005 and w.max_dist * rel < 0.06, msg
    # from the file's surface back to the wrap: larger where a shrink-wrap bridges a concavity (between a
    # quadruped's legs, under an aeroplane's wings)
    assert w.mean_dist_back * rel < 0.03, msg
    assert w.area_cv < 3.5, msg


def _tilted_ellipsoid(radii=(0.7, 1.6, 0.5)):
    """An ellipsoid symmetric about x = 0 whose triangulation is not: an icosphere turned before it is scaled."""
    v, f = icosphere(3)
    a, b = 0.31, 0.17
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return (v @ (Ry @ Rz).T) * np.array(radii), f


@pytest.mark.parametrize("side", [-1, 1])
def test_mirror_weld_makes_an_exactly_paired_closed_surface(side):
    v, f = _tilted_ellipsoid()
    assert find_symmetry(v, axis=0, faces=f) is None  # the triangulation has no mirror pairing
    w, g = mirror_weld(v, f, axis=0, side=side)
    st = mesh_stats(w, g)
    assert st["watertight"] and st["consistent"] and st["euler"] == 2 and st["components"] == 1
    s = find_symmetry(w, axis=0, tol=0.0, faces=g, require_topology=True)
    assert s is not None and s.max_asymmetry(w) == 0.0
    # every vertex lies on the input surface (up to the on-plane snap), the volume is the ellipsoid's
    assert _distance_to(w, v, f).max() < 0.05
    assert abs(st["volume"] / mesh_stats(v, f)["volume"] - 1.0) < 0.01
    # the kept side's vertices are the input's own, unmoved
    kept = v[side * v[:, 0] > 0.05]
    assert cKDTree(w).query(kept)[0].max() < 1e-12


def test_mirror_weld_refuses_an_empty_side():
    v, f = icosphere(1)
    with pytest.raises(ValueError, match="kept side"):
        mirror_weld(v + np.array([2.0, 0, 0]), f, side=-1)


def test_a_closed_mesh_without_a_pairing_is_mirror_welded_not_wrapped(tmp_path):
    v, f = _tilted_ellipsoid()
    save_obj(tmp_path / "e.obj", v, f)
    t = load_template(tmp_path / "e.obj")
    assert t.homogenised and t.shrinkwrap is None and "mirror-welded" in t.notes[-1]
    _check_template(t)


def test_an_asymmetric_closed_mesh_is_wrapped_not_welded(tmp_path):
    """A horn on one side only: a weld would copy or drop it, the wrap splits the difference."""
    v, f = _tilted_ellipsoid(radii=(1.0, 1.0, 1.0))
    d = v @ np.array([0.6, -0.48, 0.64])
    save_obj(tmp_path / "horn.obj", v * (1 + 1.2 * np.exp(-(1 - d) / 0.05))[:, None], f)
    t = load_template(tmp_path / "horn.obj")
    assert t.shrinkwrap is not None and any("not mirror-welded" in n for n in t.notes)
    _check_template(t)


def test_real_quadruped_keeps_its_legs_apart(need_data):
    """The CSM horse has no vertex pairing: its mirror weld keeps the gap between the legs that a shrink-wrap
    webs over (the file's surface lies on the template's; the wrap's misses it by 7% of the extent)."""
    path = need_data("templates", "csm_horse_2.off")
    t = load_template(path)
    assert t.homogenised and t.shrinkwrap is None
    _check_template(t)
    from deformable.io import load_mesh

    fv, ff = load_mesh(path)
    pts = t.points_from_file(trimesh.Trimesh(fv, ff, process=False).sample(3000, seed=0))
    back = _distance_to(pts, t.verts, t.faces) / 2.0  # as a fraction of the extent
    assert back.mean() < 0.005 and back.max() < 0.03
    wrap = load_template(path, homogenise="always")
    assert wrap.shrinkwrap.max_dist_back * wrap.scale / 2.0 > 0.05


def test_real_boot_homogenises_about_its_own_axis(need_data):
    t = load_template(need_data("templates", "boot_genus12.obj"), axis=2)
    msg = _report("boot_genus12.obj (axis 2)", t)
    print(msg)
    assert t.homogenised and t.n_verts == 642
    _check_wrap_quality(t, msg)
    assert t.shrinkwrap.area_cv < 0.6, msg
    assert "genus" in " ".join(t.notes)


def test_a_homogenised_template_holds_its_coarser_icosphere_levels(tmp_path):
    from deformable.template import coarse_faces, icosphere_level

    v, f = icosphere(3)
    assert icosphere_level(f) == 3 and icosphere_level(f[:, ::-1]) == 3
    assert icosphere_level(f[1:]) is None and icosphere_level(np.roll(f, 1, axis=0)) is None
    trimesh.creation.torus(major_radius=1.0, minor_radius=0.4).export(tmp_path / "torus.ply")
    t = load_template(tmp_path / "torus.ply", subdivisions=3)           # homogenised: icosphere-ordered
    assert icosphere_level(t.faces) == 3
    for level in (1, 2):
        c = coarse_faces(t.faces, level)
        n_v = 10 * 4 ** level + 2
        assert c.shape == (20 * 4 ** level, 3) and c.max() == n_v - 1
        # the coarse mesh over the wrap's first vertices is closed and faces outward like the template
        st = mesh_stats(t.verts[:n_v], c)
        assert st["watertight"] and st["consistent"] and st["euler"] == 2
        assert _signed_volume(t.verts[:n_v], c) > 0
    assert coarse_faces(t.faces, 3) is None and coarse_faces(icosphere(2)[1][1:], 1) is None


def test_points_from_file_is_the_loaders_similarity(tmp_path):
    from deformable.frame import TemplateFrame

    v, f = _symmetric_blob(2)                       # closed, symmetric: kept, so its vertices map exactly
    save_obj(tmp_path / "blob.obj", v[:, [0, 2, 1]], f)   # written y-up
    t = load_template(tmp_path / "blob.obj", frame=TemplateFrame("y", "z"))
    assert not t.homogenised
    np.testing.assert_allclose(t.points_from_file(v[:, [0, 2, 1]]), t.verts, atol=1e-9)
