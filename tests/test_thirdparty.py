"""Conversions of third-party cameras (PyTorch3D / NeRS, SoftRas) and the frame-independent viewpoint metrics."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from deformable.cameras import geodesic_deg
from fitter.inputs.collection import load_collection
from fitter.inputs.thirdparty import (
    P3D_TO_CMFIT,
    align_rotations,
    frame_rotation,
    pixel_camera_from_pytorch3d,
    pixel_camera_from_softras,
    project_pytorch3d_fov,
    project_softras,
    ray_alignment,
    read_ners_annotations,
    relative_rotation_errors,
    rotation_from_pytorch3d,
    rotation_from_softras,
    softras_eye,
    softras_look_at,
    write_ners_collection,
    write_reoriented_mesh,
    write_softras_collection,
)



def _random_rotations(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _rot_axis(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9) and np.all(np.linalg.det(R) > 0))


# ------------------------------------------------------------------------------------------------ PyTorch3D
def test_pytorch3d_rotation_projects_like_pytorch3d():
    """The same points through PyTorch3D's conventions and through ours (perspective, then weak perspective)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 3)) * 0.3
    H, W = 450, 600
    for k, Rp in enumerate(_random_rotations(5, 1)):
        T = np.array([0.2, -0.1, 3.0]) + 0.1 * rng.normal(size=3)
        fov = 40.0 + 5 * k
        ref = project_pytorch3d_fov(X, Rp, T, fov, H, W)
        R = rotation_from_pytorch3d(Rp)
        assert _is_rotation(R)
        # perspective in our camera frame: X_c = R X + C T, pixel = centre + f (x, y) / z
        Xc = X @ R.T + P3D_TO_CMFIT @ T
        f = 0.5 * min(H, W) / math.tan(math.radians(fov) / 2)
        ours = np.stack((W / 2 + f * Xc[:, 0] / Xc[:, 2], H / 2 + f * Xc[:, 1] / Xc[:, 2]), 1)
        np.testing.assert_allclose(ours, ref[:, :2], atol=1e-9)
        np.testing.assert_allclose(Xc[:, 2], ref[:, 2], atol=1e-12)  # same depth: larger z is farther
        # weak perspective: exact at the origin; near it, viewing along the ray leaves second-order errors
        # (the 1 / cos stretch of the tilted image plane), viewing along the axis first-order ones
        small = X * 1e-3
        ref_small = project_pytorch3d_fov(small, Rp, T, fov, H, W)[:, :2]
        errs = {}
        for along_ray in (True, False):
            cam = pixel_camera_from_pytorch3d(Rp, T, fov, H, W, along_ray=along_ray)
            np.testing.assert_allclose(cam.project(np.zeros((1, 3)))[0, :2],
                                       project_pytorch3d_fov(np.zeros((1, 3)), Rp, T, fov, H, W)[0, :2], atol=1e-9)
            spread = np.ptp(cam.project(small)[:, :2], axis=0).max()
            errs[along_ray] = np.abs(cam.project(small)[:, :2] - ref_small).max() / spread
        theta = math.atan(np.linalg.norm(T[:2]) / T[2])
        assert errs[True] < 0.5 * theta ** 2 + 1e-4 and errs[True] < 0.5 * errs[False]


def test_ray_alignment_is_smallest_rotation_to_axis():
    c = np.array([0.3, -0.2, 2.0])
    A = ray_alignment(c)
    assert _is_rotation(A)
    np.testing.assert_allclose(A @ (c / np.linalg.norm(c)), [0, 0, 1], atol=1e-12)
    assert abs(geodesic_deg(A, np.eye(3)) - math.degrees(math.atan2(np.linalg.norm(c[:2]), c[2]))) < 1e-9
    np.testing.assert_allclose(A @ np.cross(c, [0, 0, 1]), np.cross(c, [0, 0, 1]), atol=1e-12)  # fixes the axis
    np.testing.assert_allclose(ray_alignment(np.array([0, 0, 3.0])), np.eye(3))


def test_pytorch3d_axes_by_hand():
    """Identity PyTorch3D rotation: world +X is on the image's *left*, +Y up (rows decrease)."""
    R = rotation_from_pytorch3d(np.eye(3))
    np.testing.assert_allclose(R, np.diag([-1.0, -1.0, 1.0]))
    cam = pixel_camera_from_pytorch3d(np.eye(3), np.array([0, 0, 2.0]), 60.0, 100, 100)
    p = cam.project(np.array([[0.1, 0, 0], [0, 0.1, 0]]))
    assert p[0, 0] < 50 and abs(p[0, 1] - 50) < 1e-9
    assert p[1, 1] < 50 and abs(p[1, 0] - 50) < 1e-9


def test_pytorch3d_frame_change():
    """A reoriented template: the camera for X' = P X projects X' where the original projected X."""
    P = frame_rotation("x", "-z", "y")
    Rp, T = _random_rotations(1, 3)[0], np.array([0.0, 0.1, 2.5])
    X = np.random.default_rng(2).normal(size=(20, 3))
    a = pixel_camera_from_pytorch3d(Rp, T, 50.0, 200, 300).project(X)
    b = pixel_camera_from_pytorch3d(Rp, T, 50.0, 200, 300, frame=P).project(X @ P.T)
    np.testing.assert_allclose(a, b, atol=1e-9)
    a = pixel_camera_from_pytorch3d(Rp, T, 50.0, 200, 300, along_ray=False).project(X)
    b = pixel_camera_from_pytorch3d(Rp, T, 50.0, 200, 300, frame=P, along_ray=False).project(X @ P.T)
    np.testing.assert_allclose(a, b, atol=1e-9)


# ------------------------------------------------------------------------------------------------ SoftRas
def test_softras_eye_and_look_at_by_hand():
    # azimuth 0, elevation 0: eye on -z, looking along +z; elevation 90: eye straight above
    np.testing.assert_allclose(softras_eye(2.0, 0.0, 0.0), [0.0, 0.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(softras_eye(2.0, 90.0, 0.0), [0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(softras_eye(2.0, 0.0, 90.0), [2.0, 0.0, 0.0], atol=1e-12)
    r = softras_look_at(np.array([0.0, 0.0, -2.0]))
    np.testing.assert_allclose(r, np.eye(3), atol=1e-12)
    # SoftRas's camera frame is left-handed as an image (x right, y up, z away): r is proper, the view is not
    assert np.linalg.det(r) > 0


@pytest.mark.parametrize("el, az", [(0.0, 0.0), (30.0, -45.0), (-60.0, -345.0), (45.0, 120.0)])
def test_softras_rotation_reproduces_renders(el, az):
    """Project points SoftRas's way and with our rotation G applied to the mirrored points (x -> -x)."""
    d, S, angle = 2.732, 64, 30.0
    X = np.random.default_rng(4).normal(size=(100, 3)) * 0.2
    ref = project_softras(X, d, el, az, S, angle)
    G = rotation_from_softras(d, el, az)
    assert _is_rotation(G)
    Xm = X * np.array([-1.0, 1.0, 1.0])
    Xc = Xm @ G.T
    z = Xc[:, 2] + d  # the eye is d away along the viewing axis
    w = math.tan(math.radians(angle))
    ours = np.stack((S / 2 + S / 2 * Xc[:, 0] / z / w, S / 2 + S / 2 * Xc[:, 1] / z / w), 1)
    np.testing.assert_allclose(ours, ref[:, :2], atol=1e-9)
    np.testing.assert_allclose(z, ref[:, 2], atol=1e-9)  # same depth order: nearer is nearer
    # the weak-perspective camera is exact at the origin and first-order accurate near it
    cam = pixel_camera_from_softras(d, el, az, S, angle)
    small = Xm * 1e-3
    err = np.abs(cam.project(small)[:, :2] - project_softras(X * 1e-3, d, el, az, S, angle)[:, :2]).max()
    assert err < 1e-2 * np.ptp(cam.project(small)[:, :2], axis=0).max()


def test_softras_azimuth_turns_about_up():
    """Two views 90 degrees of azimuth apart: relative rotation is 90 degrees about the camera's vertical."""
    G0, G1 = rotation_from_softras(2.732, 0.0, 0.0), rotation_from_softras(2.732, 0.0, -90.0)
    rel = G1 @ G0.T
    assert abs(geodesic_deg(rel, np.eye(3)) - 90.0) < 1e-9
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])  # 2 sin(angle) axis
    assert abs(abs(axis[1]) - np.linalg.norm(axis)) < 1e-9  # about camera y


# ------------------------------------------------------------------------------------------------ metrics
def test_relative_errors_frame_independent_and_detect_bad_view():
    G = _random_rotations(6, 5)
    Q = _random_rotations(1, 6)[0]
    res = relative_rotation_errors(G @ Q, G)  # another object frame: no relative error
    assert res["geodesic"]["mean"] < 1e-9 and res["n_pairs"] == 15
    # perturb one view by 20 degrees about camera z: its 5 pairs are off by exactly 20
    Rp = G @ Q
    Rp[2] = _rot_axis(2, 20.0) @ Rp[2]
    res = relative_rotation_errors(Rp, G)
    geo = res["geodesic_all"]
    bad = (res["pairs"] == 2).any(1)
    np.testing.assert_allclose(geo[bad], 20.0, atol=1e-6)
    np.testing.assert_allclose(geo[~bad], 0.0, atol=1e-6)
    assert int(np.argmax(res["per_view"])) == 2
    np.testing.assert_allclose(res["geodesic"]["mean"], 20.0 * 5 / 15, atol=1e-6)


def test_angle_difference_by_hand():
    """Relative 30 deg vs 50 deg about the same axis: geodesic 20, angle difference 20; about orthogonal axes:
    angle difference 0 but geodesic > 0 (why the geodesic is the better measure)."""
    I = np.eye(3)
    res = relative_rotation_errors(np.stack([I, _rot_axis(1, 30)]), np.stack([I, _rot_axis(1, 50)]))
    assert abs(res["geodesic"]["mean"] - 20) < 1e-9 and abs(res["angle_diff"]["mean"] - 20) < 1e-9
    res = relative_rotation_errors(np.stack([I, _rot_axis(0, 30)]), np.stack([I, _rot_axis(1, 30)]))
    assert res["angle_diff"]["mean"] < 1e-9
    expected = geodesic_deg(_rot_axis(0, 30), _rot_axis(1, 30))
    assert abs(res["geodesic"]["mean"] - expected) < 1e-9 and expected > 40


def test_align_rotations_recovers_frame_and_ignores_flipped_views():
    G = _random_rotations(20, 7)
    Q = _random_rotations(1, 8)[0]
    noise = np.stack([_rot_axis(k % 3, 2.0) for k in range(20)])
    Rp = noise @ G @ Q
    al = align_rotations(Rp, G, robust=False)
    assert geodesic_deg(al.Q, Q) < 1.5 and al.errors.max() < 2.5
    # four views back to front (180 degrees about the camera's vertical): robust keeps Q, plain is dragged
    Rf = Rp.copy()
    Rf[:4] = _rot_axis(1, 180.0) @ Rf[:4]
    rob = align_rotations(Rf, G, robust=True)
    assert geodesic_deg(rob.Q, Q) < 1.5
    assert np.all(rob.errors[:4] > 170) and np.all(rob.errors[4:] < 2.5) and rob.inliers.sum() == 16
    # six views off by 60 degrees about one axis drag the plain least-squares frame, not the robust one
    Rd = Rp.copy()
    Rd[:6] = Rd[:6] @ _rot_axis(0, 60.0)
    assert geodesic_deg(align_rotations(Rd, G, robust=True).Q, Q) < 1.5
    assert geodesic_deg(align_rotations(Rd, G, robust=False).Q, Q) > 10


def test_frame_rotation_is_proper_and_maps_axes():
    P = frame_rotation("x", "-z", "y")  # the NeRS car: length z (front +z), up y
    np.testing.assert_allclose(P @ [0, 1, 0], [0, 0, 1])  # file up -> our +Z
    np.testing.assert_allclose(P @ [0, 0, -1], [0, 1, 0])  # file back (-z) -> our +Y
    P = frame_rotation("z", "-x", "y")  # the boot: length x (heel -x), up y, width z
    assert np.linalg.det(P) > 0
    np.testing.assert_allclose(P @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(P @ [-1, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(np.abs(P @ [0, 0, 1]), [1, 0, 0])
    with pytest.raises(ValueError, match="not distinct"):
        frame_rotation("x", "x", "y")
    with pytest.raises(ValueError, match="axis must be"):
        frame_rotation("x", "w", "y")


# ------------------------------------------------------------------------------------------------ collections
def test_write_softras_collection_from_fake_source(tmp_path):
    """A tiny fake source.npy: masks from alpha > 127, GT cameras that put the object where the renders do."""
    S, n = 16, 3
    src = np.zeros((n, 4, S, S), dtype=np.uint8)
    src[:, :3] = 90
    src[:, 3, 5:11, 4:12] = 200
    src[1, 3, 5:11, 4:6] = 100  # below the threshold: not object
    cams = np.array([[2.732, 0.0, 0.0], [2.732, 30.0, -15.0], [2.732, -60.0, -90.0]])
    np.save(tmp_path / "source.npy", src)
    np.save(tmp_path / "camera.npy", cams)
    P = frame_rotation("x", "z", "y")
    ids = write_softras_collection(tmp_path / "source.npy", tmp_path / "camera.npy", tmp_path / "col", frame=P)
    assert ids == ["view_000", "view_001", "view_002"]
    col = load_collection(tmp_path / "col")
    assert col.ids == ids and set(col.cameras) == set(ids)
    m = col.load("view_001").mask
    assert m.sum() == 6 * 6 and m[5:11, 6:12].all()
    assert col.load("view_000").mask.sum() == 6 * 8
    for k, iid in enumerate(ids):
        cam = col.cameras[iid]
        G = rotation_from_softras(*cams[k]) @ P.T
        np.testing.assert_allclose(cam.R, G, atol=1e-6)
        np.testing.assert_allclose(cam.t, [S / 2, S / 2])
    views = json.loads((tmp_path / "col" / "softras_views.json").read_text())
    assert views["view_002"]["azimuth"] == -90.0
    np.save(tmp_path / "bad.npy", src[:, :3])
    with pytest.raises(ValueError, match="bad.npy"):
        write_softras_collection(tmp_path / "bad.npy", tmp_path / "camera.npy", tmp_path / "col2")


def test_write_reoriented_mesh(tmp_path):
    from deformable.io import load_mesh

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], dtype=float)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    import trimesh

    trimesh.Trimesh(V, F, process=False).export(tmp_path / "t.obj")
    P = frame_rotation("x", "-z", "y")
    write_reoriented_mesh(tmp_path / "t.obj", tmp_path / "r.obj", P)
    V2, F2 = load_mesh(tmp_path / "r.obj")
    np.testing.assert_allclose(np.sort(V2, axis=0), np.sort(V @ P.T, axis=0), atol=1e-12)


# ------------------------------------------------------------------------------------------------ real data
def test_ners_collection_cameras_consistent_with_masks(tmp_path, need_data):
    """NeRS's optimised cameras, converted, put the car template over each photo's mask (frame conversion check)."""
    ners = need_data("collections", "ners_car")
    tmpl = need_data("templates", "car_ners_642.obj")
    from deformable.io import load_mesh

    P = frame_rotation("x", "-z", "y")
    ids = write_ners_collection(ners, tmp_path / "ners", frame=P)
    assert len(ids) == 8
    col = load_collection(tmp_path / "ners")
    V, _ = load_mesh(tmpl)
    V = V @ P.T
    for iid in ids:
        mask = col.load(iid).mask
        p = col.cameras[iid].project(V)
        inside = (p[:, 0] >= 0) & (p[:, 0] < mask.shape[1]) & (p[:, 1] >= 0) & (p[:, 1] < mask.shape[0])
        assert inside.mean() > 0.95, iid
        c, r = p[inside, 0].astype(int), p[inside, 1].astype(int)
        assert mask[r, c].mean() > 0.8, iid  # template vertices land on the car (perspective vs weak, template vs car)
    # the front view photo's camera is in front of the car: it looks along our +Y (towards the back)
    anns = read_ners_annotations(ners / "annotations_ners.json")
    front = "00f0f_ce2WnZ7j3bY_0pO0jm_600x450"
    assert front in anns
    R = col.cameras[front].R
    assert (R.T @ [0, 0, 1])[1] > 0.9


def test_softras_real_collection_masks(tmp_path, need_data):
    sr = need_data("collections", "softras_car")
    ids = write_softras_collection(sr / "source.npy", sr / "camera.npy", tmp_path / "sr", stride=40)
    assert len(ids) == 3
    col = load_collection(tmp_path / "sr")
    for iid in ids:
        assert 20 < col.load(iid).mask.sum() < 64 * 64 / 2


# ------------------------------------------------------------------------------------------------ the bench script
def _bench_module():
    import importlib.util

    path = Path(__file__).parents[1] / "bench" / "real_collections.py"
    spec = importlib.util.spec_from_file_location("real_collections_bench", path)
    mod = importlib.util.module_from_spec(spec)
    import sys

    sys.modules[spec.name] = mod  # dataclasses look their module up while the file runs
    spec.loader.exec_module(mod)
    return mod


def test_bench_skips_absent_data_and_refuses_repo_out(tmp_path, capsys):
    bench = _bench_module()
    assert bench.main(["--which", "shoes10,ners_car,softras_car,cub_synthetic", "--data", str(tmp_path / "none"),
                       "--out", str(tmp_path / "out"), "--no-report"]) == 0
    res = json.loads((tmp_path / "out" / "real_collections.json").read_text())
    assert {r["status"] for r in res.values()} == {"skipped"}
    assert all("data absent" in r["reason"] for r in res.values())
    with pytest.raises(SystemExit):
        bench.main(["--which", "shoes10", "--out", str(Path(__file__).parents[1] / "tmp_out")])
    assert "inside the repository" in capsys.readouterr().err


def test_bench_prepares_real_collections_in_our_frame(tmp_path, shared_data, need_data):
    """Without fitting: the prepared collections load, templates come out with x = left-right and z = up."""
    need_data("collections", "ners_car")
    need_data("collections", "shoes10")
    bench = _bench_module()
    from deformable.io import load_mesh

    class A:
        softras_stride, softras_template, cub_n = 40, "aeroplane", 6

    for name, (lr, length, up) in {"ners_car": (0.78, 2.0, 0.58), "shoes10": (0.11, 0.31, 0.2)}.items():
        prep = bench.PREPARE[name](shared_data, tmp_path / name, A)
        col = load_collection(prep.collection)
        assert len(col.ids) in (8, 10)
        ext = np.ptp(load_mesh(prep.template)[0], axis=0)
        np.testing.assert_allclose(ext / ext.max(), np.array([lr, length, up]) / max(lr, length, up), atol=0.03)
        assert Path(__file__).parents[1] not in Path(prep.collection).resolve().parents
