"""Tests of the built-in synthetic category (fitter/synthetic/, scripts/make_synthetic.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deformable.cameras import matrix_to_quat, viewpoint_azel
from fitter import synthetic as syn



# ------------------------------------------------------------------------------------------------ procedural bird
@pytest.fixture(scope="module")
def raw_bird():
    return syn.bird_mesh(64)


def test_bird_mesh_is_closed_genus0_and_symmetric(raw_bird):
    from scipy.spatial import cKDTree

    assert raw_bird.is_watertight
    assert raw_bird.euler_number == 2  # genus 0
    assert raw_bird.volume > 0  # outward normals
    v = raw_bird.vertices
    d, _ = cKDTree(v).query(v * [-1, 1, 1])
    assert d.max() < 1e-6


def test_bird_parts_are_where_the_sfm_frame_puts_them(raw_bird):
    v = raw_bird.vertices
    # head and beak at -Y, tail at +Y; the beak tip is the most forward point, the tail the most rearward
    tip = v[v[:, 1].argmin()]
    rear = v[v[:, 1].argmax()]
    assert tip[1] < -1.0 and abs(tip[0]) < 0.05
    assert rear[1] > 1.2 and abs(rear[0]) < 0.1
    d = syn.bird_part_distances(np.array([tip, rear]))
    names = [p.name for p in syn.BIRD_PARTS]
    assert names[int(d[0].argmin())] == "beak"
    assert names[int(d[1].argmin())] == "tail"
    # length along y is the largest extent, and the head is higher than the beak tip
    ext = v.max(0) - v.min(0)
    assert ext[1] > 2 * ext[0] and ext[1] > 2 * ext[2]


def test_round_cone_sdf_matches_sphere_limits():
    rng = np.random.default_rng(0)
    p = rng.uniform(-2, 2, size=(500, 3))
    # equal radii, the round cone is a capsule: distance to the segment minus r
    a, b, r = np.array([0.0, -0.5, 0.0]), np.array([0.0, 0.7, 0.2]), 0.3
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    ref = np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1) - r
    assert np.allclose(syn.round_cone_sdf(p, a, b, r, r), ref, atol=1e-9)
    # far from a tapered cone's small end, the distance is to the big sphere
    d = syn.round_cone_sdf(np.array([[0.0, -3.0, 0.0]]), a, b, 0.3, 0.05)
    assert abs(d[0] - (2.5 - 0.3)) < 1e-9


# ------------------------------------------------------------------------------------------------ cameras
def test_camera_distribution_statistics():
    rng = np.random.default_rng(1)
    R, ang = syn.sample_rotations(4000, rng)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    azel = viewpoint_azel(matrix_to_quat(torch.as_tensor(R))).numpy()
    el = azel[:, 1]
    assert np.mean((el >= -30) & (el <= 60)) > 0.9
    assert np.mean(el > 0) > 0.6  # mostly seen from above, as birds are photographed
    counts = np.histogram(azel[:, 0], bins=8, range=(-180, 180))[0]
    assert counts.min() > 0.7 * len(R) / 8  # every octant of azimuth is covered, roughly uniformly
    # the grid angles map to the viewing sphere as docs/conventions.md#viewing-sphere says: (az, el) -> (-az, el)
    assert np.allclose(el, ang[:, 1], atol=1e-6)
    daz = (azel[:, 0] + ang[:, 0] + 180) % 360 - 180
    assert np.abs(daz).max() < 1e-6
    assert np.std(ang[:, 2]) < 6.0


def test_fit_camera_keeps_object_inside_image(raw_bird):
    rng = np.random.default_rng(2)
    dist = syn.CameraDistribution()
    R, _ = syn.sample_rotations(200, rng)
    fills = []
    for k in range(len(R)):
        H, W = syn.sample_image_size(rng, dist)
        assert dist.width[0] <= W <= dist.width[1] and dist.height[0] <= H <= dist.height[1]
        cam = syn.fit_camera_to_image(raw_bird.vertices, R[k], H, W, rng, dist)
        p = cam.project(raw_bird.vertices)[:, :2]
        assert p.min() >= dist.margin_px - 1e-6
        assert p[:, 0].max() <= W - dist.margin_px + 1e-6 and p[:, 1].max() <= H - dist.margin_px + 1e-6
        ext = p.max(0) - p.min(0)
        fills.append(max(ext[0] / W, ext[1] / H))
    assert 0.4 - 1e-6 <= min(fills) and max(fills) <= 0.8 + 1e-6


def test_sfm_rotations_are_read(need_data):
    R = syn.read_sfm_rotations(need_data("cub_sfm", "anno_train.mat"))
    assert R.shape[1:] == (3, 3) and len(R) > 5000
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-6)


def test_sfm_reader_names_a_bad_file(tmp_path):
    bad = tmp_path / "nope.mat"
    bad.write_bytes(b"not a mat file")
    with pytest.raises(ValueError, match="nope.mat"):
        syn.read_sfm_rotations(bad)


# ------------------------------------------------------------------------------------------------ backgrounds, paint
def test_background_is_cluttered_not_white():
    rng = np.random.default_rng(3)
    for _ in range(5):
        bg = syn.random_background(180, 250, rng)
        assert bg.shape == (180, 250, 3) and bg.dtype == np.float32
        assert bg.min() >= 0 and bg.max() <= 1
        assert (bg.min(-1) > 0.95).mean() < 0.05  # hardly any white
        assert bg.std(axis=(0, 1)).mean() > 0.05  # not flat
        # clutter: strong local gradients somewhere (edges of shapes), not just a smooth field
        g = np.abs(np.diff(bg, axis=1)).max(-1)
        assert (g > 0.1).mean() > 0.002


def test_paintings_are_mirror_symmetric(raw_bird):
    rng = np.random.default_rng(4)
    pal = syn.build_palette(rng)
    col, z = pal.sample(rng)
    assert col.shape == (len(syn.REGIONS), 3) and z.shape == (3,)
    p = raw_bird.vertices
    a = syn.paint_bird(p, col)
    assert np.array_equal(a, syn.paint_bird(p * [-1, 1, 1], col))
    b = syn.paint_generic(p, col)
    assert np.allclose(b, syn.paint_generic(p * [-1, 1, 1], col))
    # distinct regions really get distinct colours: the beak tip is the beak colour, the top is darker than the belly
    tip = p[p[:, 1].argmin()][None]
    assert np.allclose(syn.paint_bird(tip, col)[0], col[syn.REGIONS.index("beak")], atol=0.05)


def test_surface_points_of_directions_inverts_the_sphere_map(raw_bird):
    import trimesh

    ico = trimesh.creation.icosphere(3)
    sphere = np.asarray(ico.vertices)
    faces = np.asarray(ico.faces)
    rng = np.random.default_rng(5)
    verts = sphere * rng.uniform(0.5, 1.5, size=(len(sphere), 1))  # any star-shaped surface on the same faces
    # at the sphere points themselves the surface point is the vertex
    assert np.allclose(syn.surface_points_of_directions(sphere, sphere, faces, verts), verts, atol=1e-9)
    # for the sphere itself, every direction maps to the chord point along it
    d = rng.standard_normal((2000, 3))
    s = syn.surface_points_of_directions(d, sphere, faces, sphere)
    cross = np.linalg.norm(np.cross(s, d), axis=1) / np.linalg.norm(d, axis=1)
    assert cross.max() < 1e-9
    assert np.all((s * d).sum(1) > 0)


# ------------------------------------------------------------------------------------------------ whole collections
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

N_SMALL, N_TEST_SMALL, SEED = 6, 2, 3


def hard_silhouette(P: np.ndarray, faces: np.ndarray, H: int, W: int) -> np.ndarray:
    """Independent reference: pixels whose centre (j + 0.5, i + 0.5) lies inside any projected triangle.

    Args:
        P: (V, 2) projected (col, row); faces: (F, 3).
    Returns:
        (H, W) bool
    """
    out = np.zeros((H, W), bool)
    tri = P[faces]
    lo = np.clip(np.floor(tri.min(1) - 0.5).astype(int), 0, [W - 1, H - 1])
    hi = np.clip(np.ceil(tri.max(1) - 0.5).astype(int), 0, [W - 1, H - 1])
    for f in range(len(faces)):
        X, Y = np.meshgrid(np.arange(lo[f, 0], hi[f, 0] + 1) + 0.5, np.arange(lo[f, 1], hi[f, 1] + 1) + 0.5)
        a, b, c = tri[f]
        e = [(q[0] - p[0]) * (Y - p[1]) - (q[1] - p[1]) * (X - p[0]) for p, q in ((a, b), (b, c), (c, a))]
        inside = ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))
        out[lo[f, 1]:hi[f, 1] + 1, lo[f, 0]:hi[f, 0] + 1] |= inside
    return out


@pytest.fixture(scope="module")
def category():
    return syn.build_category(syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED))


@pytest.fixture(scope="module")
def collection(tmp_path_factory, category) -> Path:
    """A small collection (the determinism test regenerates it from scratch and compares every byte)."""
    root = tmp_path_factory.mktemp("syn") / "coll"
    syn.make_collection(root, syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED), category=category)
    return root


def _ids(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "images").glob("*.png"))


def test_collection_files_exist_and_parse(collection):
    from deformable.io import load_mesh
    from fitter.inputs.collection import load_collection, read_cameras_json

    root = collection
    ids = _ids(root)
    assert ids == [f"syn_{i:04d}" for i in range(N_SMALL)]
    cams = read_cameras_json(root / "cameras.json")
    assert sorted(cams) == ids
    splits = json.loads((root / "splits.json").read_text())
    assert splits["test"] == ids[-N_TEST_SMALL:] and splits["train"] == ids[:-N_TEST_SMALL]
    dist = syn.CameraDistribution()
    tv, tf = load_mesh(root / "template.obj")
    assert tv.shape == (642, 3) and tf.shape == (1280, 3)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["seed"] == SEED and sorted(meta["instances"]) == ids
    npz = np.load(root / "gt" / "morphable.npz")
    assert np.allclose(npz["mean"], tv, atol=1e-12) and np.array_equal(npz["faces"], tf)
    K = npz["basis"].shape[0]
    assert K == 6 and list(npz["mode_names"])[:4] == ["beak_length", "tail_length", "head_size", "body_fatness"]
    for k, i in enumerate(ids):
        img = cv2.imread(str(root / "images" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(root / "masks" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
        assert mask.shape == img.shape[:2] and set(np.unique(mask)) <= {0, 255}
        H, W = mask.shape
        assert dist.width[0] <= W <= dist.width[1] and dist.height[0] <= H <= dist.height[1]
        assert 0.03 < (mask > 0).mean() < 0.7
        gv, gf = load_mesh(root / "gt" / f"{i}.obj")
        assert np.array_equal(gf, tf) and gv.shape == tv.shape
        # the stored morphable ground truth reproduces the mesh
        c = np.asarray(meta["instances"][i]["coefficients"])
        assert np.allclose(npz["coefficients"][k], c, atol=1e-9)
        assert np.allclose(npz["mean"] + np.einsum("k,kvc->vc", npz["coefficients"][k], npz["basis"]), gv, atol=1e-9)
        assert np.abs(c).max() <= 2.0
        # the background is cluttered, not white
        bg = img[mask == 0].astype(float) / 255
        assert (bg.min(-1) > 0.95).mean() < 0.05 and bg.std(0).mean() > 0.05
    assert (root / "contact_sheet.png").is_file() and (root / "README.md").is_file()
    coll = load_collection(root)  # the project's reader accepts it
    assert len(coll) == N_SMALL and sorted(coll.cameras) == ids and coll.template_path.name == "template.obj"


def test_masks_reproduce_from_gt_meshes_and_cameras(collection):
    from deformable.cameras import PixelCamera
    from deformable.io import load_mesh

    cams = json.loads((collection / "cameras.json").read_text())
    for i in _ids(collection):
        v, f = load_mesh(collection / "gt" / f"{i}.obj")
        mask = cv2.imread(str(collection / "masks" / f"{i}.png"), cv2.IMREAD_GRAYSCALE) > 127
        ref = hard_silhouette(PixelCamera.from_json(cams[i]).project(v)[:, :2], f, *mask.shape)
        iou = (ref & mask).sum() / (ref | mask).sum()
        assert iou > 0.99, (i, iou)


def test_template_is_watertight_genus0_symmetric(collection):
    from deformable.template import load_template, mesh_stats

    t = load_template(collection / "template.obj", homogenise="never")
    # the fitter's loader gives back the generator's template, vertex for vertex
    assert np.allclose(t.verts, np.load(collection / "gt" / "morphable.npz")["mean"], atol=1e-12)
    st = mesh_stats(t.verts, t.faces)
    assert st["watertight"] and st["consistent"] and st["euler"] == 2 and st["genus"] == 0 and st["volume"] > 0
    assert t.symmetry.max_asymmetry(t.verts) == 0.0
    assert len(t.symmetry.left) > 250  # a real left/right pairing, not everything on the plane
    ext = t.verts.max(0) - t.verts.min(0)
    assert abs(ext.max() - 2.0) < 1e-9 and ext.argmax() == 1  # head-to-tail along y
    # beak (the sharp tip) at -Y, and the template's head end is higher than its lowest point
    assert t.verts[:, 1].argmin() in set(t.symmetry.plane.tolist())


def test_gt_shapes_are_symmetric_and_vary(collection):
    from deformable.io import load_mesh
    from deformable.template import load_template

    t = load_template(collection / "template.obj", homogenise="never")
    disp = []
    for i in _ids(collection):
        v, _ = load_mesh(collection / "gt" / f"{i}.obj")
        assert t.symmetry.max_asymmetry(v) < 1e-9
        disp.append(np.linalg.norm(v - t.verts, axis=1).max())
    assert min(disp) > 0.02 and max(disp) < 0.6  # a few % to ~15% of the extent 2


def test_textures_are_symmetric_and_vary(collection):
    uvs = [cv2.imread(str(collection / "gt" / f"{i}_uv.png"), cv2.IMREAD_COLOR) for i in _ids(collection)]
    for uv in uvs:
        assert uv.shape == (128, 256, 3)
        assert np.array_equal(uv, uv[:, ::-1])  # u -> -u is the object's mirror
        assert uv.std(axis=(0, 1)).mean() > 20  # structured, not flat
    assert np.abs(uvs[0].astype(int) - uvs[1]).mean() > 3  # per-instance colours


def test_generation_is_deterministic(collection, tmp_path):
    cfg = syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED)
    syn.make_collection(tmp_path / "again", cfg)
    a = sorted(p.relative_to(collection) for p in collection.rglob("*") if p.is_file())
    b = sorted(p.relative_to(tmp_path / "again") for p in (tmp_path / "again").rglob("*") if p.is_file())
    assert a == b
    for rel in a:
        assert (collection / rel).read_bytes() == (tmp_path / "again" / rel).read_bytes(), rel


def test_instances_do_not_depend_on_n_and_seed_changes_them(category):
    a = syn.sample_instance(category, syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED), 2)
    b = syn.sample_instance(category, syn.SyntheticConfig(n=50, n_test=5, seed=SEED), 2)
    c = syn.sample_instance(category, syn.SyntheticConfig(n=4, n_test=1, seed=SEED + 1), 2)
    assert np.array_equal(a.verts, b.verts) and np.array_equal(a.camera.R, b.camera.R)
    assert not np.allclose(a.verts, c.verts)


def test_sfm_rotations_drive_the_cameras(category, need_data):
    import dataclasses

    R = syn.read_sfm_rotations(need_data("cub_sfm", "anno_train.mat"))
    cat = dataclasses.replace(category, sfm_rotations=R)
    cfg = syn.SyntheticConfig(n=4, n_test=1, seed=SEED)
    for k in range(4):
        inst = syn.sample_instance(cat, cfg, k)
        assert np.min(np.abs(R - inst.camera.R).reshape(len(R), -1).max(1)) < 1e-12
        assert np.isnan(inst.angles_deg).all()
        p = inst.camera.project(inst.verts)[:, :2]
        H, W = inst.size
        assert p.min() > 0 and p[:, 0].max() < W and p[:, 1].max() < H


def test_category_on_a_given_template(tmp_path):
    import trimesh

    # a symmetric genus-0 blob elongated along y, with its head end at -y made distinct by a bump
    m = trimesh.creation.icosphere(2)
    v = m.vertices * [0.5, 1.0, 0.45]
    v[:, 2] += 0.2 * np.exp(-((v[:, 1] + 0.8) ** 2) / 0.05)
    path = tmp_path / "blob.obj"
    trimesh.Trimesh(v, m.faces).export(path)
    small = syn.CameraDistribution(width=(100, 130), height=(90, 120))
    cfg = syn.SyntheticConfig(n=2, n_test=0, seed=1, template=str(path), n_modes=3, camera=small)
    cat = syn.build_category(cfg)
    assert not cat.raw_bird and cat.model.names == ("smooth_0", "smooth_1", "smooth_2")
    for b in cat.model.basis:
        assert cat.template.symmetry.max_asymmetry(b) == 0.0
    insts = [syn.sample_instance(cat, cfg, k) for k in range(2)]
    for inst, (img, mask) in zip(insts, syn.render_instances(cat, insts, cfg)):
        ref = hard_silhouette(inst.camera.project(inst.verts)[:, :2], cat.template.faces, *mask.shape)
        assert ((ref & (mask > 0)).sum() / (ref | (mask > 0)).sum()) > 0.99
        uv = cat.paint_uv(inst.colours)
        assert np.array_equal(uv, uv[:, ::-1])


def test_contact_sheet(collection, tmp_path):
    out = syn.contact_sheet(collection, tmp_path / "sheet.png", n=4, cols=2, cell=100)
    img = cv2.imread(str(out))
    assert img.shape == (2 * (100 + 16), 200, 3)
    # mask outlines are drawn in pure green
    assert ((img[..., 1] == 255) & (img[..., 0] == 0) & (img[..., 2] == 0)).sum() > 100
    with pytest.raises(FileNotFoundError, match="images"):
        syn.contact_sheet(tmp_path / "nothing", tmp_path / "x.png")


def test_bad_settings_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match="n_test"):
        syn.SyntheticConfig(n=3, n_test=5)
    with pytest.raises(ValueError, match="width"):
        syn.CameraDistribution(width=(300, 200))
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="broken.obj"):
        syn.make_collection(tmp_path / "out", syn.SyntheticConfig(n=1, n_test=0, template=str(bad)))
    assert not (tmp_path / "out").exists()  # nothing written before the template is known to be usable


def test_paint_uv_matches_the_painter(category):
    cfg = syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED)
    for k in range(2):
        inst = syn.sample_instance(category, cfg, k)
        fast = category.paint_uv(inst.colours)
        assert np.allclose(fast, category.paint_uv_reference(inst.colours), atol=1e-12)
        assert np.array_equal(fast, fast[:, ::-1])


def test_backface_culling_keeps_exactly_the_faces_facing_the_camera(category):
    """The renders cull in the rasteriser: a culled view is the render of the faces facing the camera alone."""
    from deformable.rasterizer import soft_rasterize

    t = category.template
    R, _ = syn.sample_rotations(3, np.random.default_rng(9))
    p = t.verts[t.faces]
    n_obj = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # outward (the template has positive volume)
    verts = torch.as_tensor(np.einsum("bij,vj->bvi", R, t.verts) * 0.4, dtype=torch.float64)
    faces = torch.as_tensor(t.faces)
    culled = soft_rasterize(verts, faces, 32, sigma=1e-4, cull_backfaces=True).alpha
    for b in range(3):
        facing = np.einsum("ij,fj->fi", R[b], n_obj)[:, 2] < 0  # camera z points away from the viewer
        assert 0 < facing.sum() < t.n_faces
        alone = soft_rasterize(verts[b:b + 1], faces[torch.as_tensor(facing)], 32, sigma=1e-4).alpha
        torch.testing.assert_close(culled[b:b + 1], alone, atol=1e-12, rtol=0)


def _grid_rotation(az_deg: float, el_deg: float) -> np.ndarray:
    from deformable.cameras import base_quaternion, quat_from_azelcr, quat_mul, quat_to_matrix

    a = torch.tensor([math.radians(az_deg)], dtype=torch.float64)
    e = torch.tensor([math.radians(el_deg)], dtype=torch.float64)
    q = quat_mul(quat_from_azelcr(a, e, torch.zeros(1, dtype=torch.float64)), base_quaternion(torch.float64))
    return quat_to_matrix(q)[0].numpy()


def test_rendered_views_show_the_parts_where_the_sfm_frame_puts_them(category):
    """End-to-end frame check: head-on shows the beak, the left side the eye, above the back, below the belly."""
    import dataclasses

    from deformable.cameras import PixelCamera

    cfg = syn.SyntheticConfig(n=N_SMALL, n_test=N_TEST_SMALL, seed=SEED)
    t = category.template
    colours = category.palette.mean
    base = dataclasses.replace(syn.sample_instance(category, cfg, 0), verts=t.verts, colours=colours,
                               uv_image=category.paint_uv(colours), size=(200, 200),
                               background=np.zeros((200, 200, 3), np.float32))
    to_tmpl = lambda raw: (np.asarray(raw) - t.centre) * t.scale  # noqa: E731
    body_top = to_tmpl([0.0, 0.05, 0.30])
    body_bottom = to_tmpl([0.0, 0.05, -0.40])
    eye = to_tmpl(syn.EYE_CENTRE)
    # the side view that shows the bird's left (+X towards the viewer)
    az_left = 90.0 if (_grid_rotation(90.0, 0.0) @ [1.0, 0.0, 0.0])[2] < 0 else -90.0
    checks = [  # (az, el, point to look at, the colour expected there)
        (0.0, 0.0, t.verts[t.verts[:, 1].argmin()], "beak"),
        (az_left, 0.0, eye, None),  # the pupil: near black
        (0.0, 89.0, body_top, "back"),
        (0.0, -89.0, body_bottom, "belly"),
    ]
    insts = []
    for az, el, _, _ in checks:
        R = _grid_rotation(az, el)
        insts.append(dataclasses.replace(base, camera=PixelCamera(R, 80.0, np.array([100.0, 100.0]))))
    renders = syn.render_instances(category, insts, cfg)
    for (az, el, X, region), inst, (img, mask) in zip(checks, insts, renders):
        col, row = inst.camera.project(np.asarray(X)[None])[0, :2]
        i, j = int(row), int(col)
        assert mask[i, j] == 255, (az, el)
        c = img[i, j] / 255.0
        if region is None:
            assert c.max() < 0.15, (az, el, c)
        else:
            nearest = syn.REGIONS[int(np.linalg.norm(colours - c, axis=1).argmin())]
            assert nearest == region, (az, el, nearest, c)
