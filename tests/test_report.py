"""fitter/results/report.py on a tiny fake RUN folder written here in the layout of fitter/results/outputs.py."""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import test_evaluate as TE  # the rotation and polygon-fill helpers of the small runs
import torch

from deformable.cameras import NDCCameras, PixelCamera, matrix_to_quat, multiplex_grid, quat_to_matrix, random_rotation_quats
from deformable.io import save_obj
from deformable.symmetry import find_symmetry
from deformable.template import icosphere
from fitter.results import report as rep
from fitter.inputs.collection import write_cameras_json
from fitter.inputs.preprocess import prepare_sample


def _has_rasterizer() -> bool:
    try:
        import deformable.rasterizer  # noqa: F401
        return True
    except ImportError:
        return False


needs_rasterizer = pytest.mark.skipif(not _has_rasterizer(), reason="deformable/rasterizer.py is not available")


def make_fake_run(root: Path, n: int = 3, K: int = 4, seed: int = 0, subdivisions: int = 2) -> dict:
    """A RUN folder (fitter/results/outputs.py layout) of stretched icospheres and the collection they were 'fitted' to."""
    rng = np.random.default_rng(seed)
    run, coll = root / "run", root / "coll"
    (run / "model").mkdir(parents=True)
    v0, f = icosphere(subdivisions)
    sym = find_symmetry(v0, axis=0, faces=f)
    free0 = sym.to_free(torch.from_numpy(v0)).numpy()
    basis = np.zeros((2,) + free0.shape)
    basis[0][:, 1] = free0[:, 1]  # stretch towards the tail
    basis[1][:, 2] = free0[:, 2]  # taller
    coef = rng.normal(size=(n, 2)) * np.array([0.3, 0.1])
    residual = np.zeros((n,) + free0.shape)
    tex_mean = np.zeros((3, 8, 16))
    tex_basis = rng.normal(size=(2, 3, 8, 16))
    tex_code = rng.normal(size=(n, 2))
    ids = [f"i{k:02d}" for k in range(n)]
    free = free0 + np.einsum("nm,mvc->nvc", coef, basis) + residual
    full = sym.to_full(torch.from_numpy(free)).numpy()
    np.savez_compressed(
        run / "model" / "model.npz", ids=np.array(ids), faces=f, template_verts=v0, sphere=v0,
        sym_plane=sym.plane, sym_left=sym.left, sym_right=sym.right, sym_axis=sym.axis,
        mean=free0, basis=basis, coef=coef, residual=residual, tex_mean=tex_mean, tex_basis=tex_basis,
        tex_code=tex_code)
    R_gt = quat_to_matrix(random_rotation_quats(n, torch.Generator().manual_seed(seed), dtype=torch.float64)).numpy()
    gt, best, multiplex = {}, {}, {}
    (coll / "images").mkdir(parents=True)
    (coll / "masks").mkdir()
    for k, i in enumerate(ids):
        H, W = (90, 120) if k % 2 else (110, 80)
        cam = PixelCamera(R_gt[k], 0.3 * min(H, W), np.array([0.5 * W, 0.48 * H]))
        gt[i] = cam
        best[i] = PixelCamera(TE._rz(10.0 * k) @ cam.R, cam.s, cam.t)  # instance k is off by 10 k degrees
        mask = TE._fill_silhouette(full[k], f, cam, (H, W))
        img = (rng.uniform(0, 255, size=(H, W, 3))).astype(np.uint8)
        img[mask > 0] = (40, 160, 220)
        cv2.imwrite(str(coll / "images" / f"{i}.png"), img)
        cv2.imwrite(str(coll / "masks" / f"{i}.png"), mask)
        w = rng.dirichlet(np.ones(K))
        w = np.sort(w)[::-1]
        hyps = [best[i]] + [PixelCamera(best[i].R @ TE._rz(60.0 * j), cam.s, cam.t) for j in range(1, K)]  # other azimuths
        multiplex[i] = [dict(h.to_json(), weight=float(w[j]), mask_loss=0.1 * j, pixel_loss=0.2 * j)
                        for j, h in enumerate(hyps)]
        uv = torch.sigmoid(torch.from_numpy(tex_mean + np.einsum("m,mchw->chw", tex_code[k], tex_basis)))
        save_obj(run / "instances" / f"{i}.obj", full[k], f, texture=uv.permute(1, 2, 0).numpy(), sphere=v0)
    write_cameras_json(coll / "cameras.json", gt)
    (coll / "splits.json").write_text(json.dumps({"train": ids, "test": []}))
    write_cameras_json(run / "cameras.json", best)
    (run / "multiplex.json").write_text(json.dumps(multiplex))
    with open(run / "log.jsonl", "w") as fh:
        for r in range(-1, 5):
            fh.write(json.dumps({"round": r, "size": 64, "K": K, "mask": 0.5 / (r + 2), "pixel": 0.2 + 0.01 * r,
                                 "best_weight": 0.5 + 0.05 * r, "rot_err_mean": 40.0 / (r + 2), "note": "text"}) + "\n")
    (run / "metrics.json").write_text(json.dumps({"cameras": {"rotation_mean": 10.0, "rotation_median": 10.0,
                                                              "w_az": 1.5}, "masks": {"soft": 0.9}}))
    (run / "restarts.json").write_text(json.dumps([
        {"instance": 0, "hypothesis": 2, "reason": "collapsed", "loss_before": 0.5, "loss_after": 0.3,
         "instance_best_before": 0.2, "improved": True},
        {"instance": 1, "hypothesis": 3, "reason": "poor", "loss_before": 0.4, "loss_after": 0.45,
         "instance_best_before": 0.2, "improved": False}]))
    (run / "config.json").write_text(json.dumps({"padding": 0.05, "grid": [8, 5]}))
    (run / "skipped.json").write_text("[]")
    return {"run": run, "coll": coll, "ids": ids, "gt": gt, "best": best, "full": full, "faces": f, "sym": sym,
            "coef": coef, "basis": basis}


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_run(tmp_path_factory.mktemp("report"))


def _referenced_pngs(page: Path) -> list[Path]:
    srcs = re.findall(r'<img src="([^"]+)"', page.read_text())
    return [page.parent / s for s in srcs]


def _check_pngs(page: Path) -> list[Path]:
    pngs = _referenced_pngs(page)
    for p in pngs:
        assert p.is_file() and p.suffix == ".png", p
        assert p.parent == page.parent / "report"
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 50 and img.std() > 5, p  # a real picture, not blank
    return pngs


# ---------------------------------------------------------------------------------------------------------------
# Pure helpers
# ---------------------------------------------------------------------------------------------------------------
def test_multiplex_azel_of_grid_cameras():
    q = multiplex_grid(8, 5, dtype=torch.float64)
    R = quat_to_matrix(q).numpy()
    mp = {"a": [{"R": R[k].tolist(), "weight": 1.0 / 40} for k in range(40)]}
    azel, w = rep.multiplex_azel(mp)
    assert azel.shape == (40, 2) and np.allclose(w, 1 / 40)
    # docs/conventions.md#viewing-sphere: grid camera (az_k, el_k) sits at (-az_k mod 360, el_k) on the viewing sphere
    az_k = np.repeat(np.arange(8) * 45.0, 5)
    el_k = np.tile(np.linspace(-90, 90, 7)[1:-1], 8)
    d_az = (azel[:, 0] + az_k + 180.0) % 360.0 - 180.0
    assert np.abs(d_az).max() < 1e-6 and np.abs(azel[:, 1] - el_k).max() < 1e-6
    assert rep.multiplex_azel(mp, ids=["missing"])[0].shape == (0, 2)


def test_shape_pca_recovers_known_modes():
    rng = np.random.default_rng(1)
    V = 50
    mean = torch.from_numpy(rng.normal(size=(V, 3)))
    d1 = torch.from_numpy(rng.normal(size=(V, 3)))
    d1 /= d1.norm()
    d2 = torch.from_numpy(rng.normal(size=(V, 3)))
    d2 -= (d2 * d1).sum() * d1
    d2 /= d2.norm()
    a = torch.from_numpy(rng.normal(size=200) * 3.0)
    b = torch.from_numpy(rng.normal(size=200) * 1.0)
    a, b = a - a.mean(), b - b.mean()
    X = mean + a[:, None, None] * d1 + b[:, None, None] * d2
    m, dirs, sd = rep.shape_pca(X, 3)
    assert dirs.shape == (2, V, 3) and sd.shape == (2,)  # the third component is zero: dropped
    assert torch.allclose(m, mean, atol=1e-10)
    assert abs(float((dirs[0] * d1).sum())) == pytest.approx(1.0, abs=1e-6)
    assert abs(float((dirs[1] * d2).sum())) == pytest.approx(1.0, abs=1e-3)
    assert float(sd[0]) == pytest.approx(float(a.std()), rel=0.05)
    assert float(sd[1]) == pytest.approx(float(b.std()), rel=0.15)
    m1, dirs1, sd1 = rep.shape_pca(X[:1])
    assert dirs1.shape[0] == 0 and torch.allclose(m1, X[0])


def test_turn_about_vertical_keeps_up_and_composes():
    R = quat_to_matrix(random_rotation_quats(5, torch.Generator().manual_seed(3), dtype=torch.float64))
    R90 = rep.turn_about_vertical(R, 90.0)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.allclose(R90 @ z, R @ z, atol=1e-12)  # the object's up stays where the camera saw it
    x = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(R90 @ x, R @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rep.turn_about_vertical(rep.turn_about_vertical(R, 180.0), 180.0), R, atol=1e-12)


def test_curve_groups():
    rows = [{"round": -1, "mask": 0.5, "note": "x", "flag": True}, {"round": 0, "mask": 0.4, "rot_err_mean": 3.0,
            "rot_err_median": 2.0, "best_weight": 0.5, "pixel": float("nan")}]
    assert rep.curve_groups(rows) == [["mask"], ["rot_err_mean", "rot_err_median"], ["best_weight"]]


def test_flatten_table():
    rows = dict(rep.flatten_table({"a": {"b": 1.23456, "c": [1, 2]}, "d": None, "e": True, "f": "x"}))
    assert rows == {"a.b": "1.235", "a.c": "1, 2", "d": "None", "e": "True", "f": "x"}


# ---------------------------------------------------------------------------------------------------------------
# Renders
# ---------------------------------------------------------------------------------------------------------------
@needs_rasterizer
def test_render_area_of_a_framed_sphere():
    v, f = icosphere(3)
    V = torch.from_numpy(v)[None].float()
    R = torch.eye(3)[None]
    s, t = rep.frame_ndc_camera(V, R, fill=0.5)
    assert torch.allclose(t, torch.zeros(1, 2), atol=1e-6)
    S = 96
    rgb, alpha = rep.render_meshes(V, torch.from_numpy(f), NDCCameras(s, t, matrix_to_quat(R)), S, shade=True)
    # a unit sphere at scale 0.5 covers pi 0.5^2 of the 4 NDC^2 image
    assert alpha.sum() / S ** 2 == pytest.approx(math.pi * 0.25 / 4.0, rel=0.02)
    assert rgb.shape == (1, S, S, 3) and np.allclose(rgb[0, 0, 0], 1.0)  # white background
    inside = rgb[0][alpha[0] > 0.99]
    assert inside.max() <= 1.0 and inside.min() >= rep.AMBIENT * 0.7 - 1e-6 and inside.std() > 0.02  # shaded


@needs_rasterizer
def test_best_camera_render_matches_the_input_mask(fake):
    """The report's best-camera view (pixel camera -> crop NDC) lands on the instance's mask crop."""
    shapes = rep.read_fitted_shapes(fake["run"])
    assert shapes.ids == fake["ids"]
    assert np.allclose(shapes.verts.numpy(), fake["full"], atol=1e-5)
    for k, i in enumerate(fake["ids"]):
        img = cv2.imread(str(fake["coll"] / "images" / f"{i}.png"))[:, :, ::-1] / 255.0
        mask = cv2.imread(str(fake["coll"] / "masks" / f"{i}.png"), cv2.IMREAD_GRAYSCALE) / 255.0
        _, msk, _, crop = prepare_sample(img, mask, size=64, padding=0.05)
        s, t, q = crop.camera_to_ndc(fake["gt"][i])
        cam = NDCCameras(torch.tensor([s]), torch.as_tensor(t)[None], torch.as_tensor(q)[None])
        _, alpha = rep.render_meshes(shapes.verts[k:k + 1], shapes.faces, cam, 64)
        a, m = alpha[0] > 0.5, msk > 0.5
        assert (a & m).sum() / (a | m).sum() > 0.9, i


# ---------------------------------------------------------------------------------------------------------------
# The page
# ---------------------------------------------------------------------------------------------------------------
def test_full_report(fake):
    page = rep.write_report(fake["run"], fake["coll"], "train")
    assert page == fake["run"] / "report.html" and page.is_file()
    text = page.read_text()
    pngs = {p.name for p in _check_pngs(page)}
    assert {"viewpoints.png", "curves.png"} <= pngs
    if _has_rasterizer():
        assert {"instances.png", "pca.png"} <= pngs
        assert "failed" not in text and "not available" not in text
    assert "metrics.json" in text and "rotation_mean" in text and "restarts.json" in text
    # the restart table counts what restarts.json holds
    assert re.search(r"<td>restarts</td><td>2</td>", text) and re.search(r"<td>improved</td><td>1</td>", text)
    assert "ground truth" in text and "<td>ground-truth cameras</td><td>3</td>" in text


def test_report_without_ground_truth_or_metrics(fake, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(fake["run"], run)
    (run / "metrics.json").unlink()
    (run / "restarts.json").unlink()
    page = rep.write_report(run, None, render_size=64)
    text = page.read_text()
    pngs = {p.name for p in _check_pngs(page)}
    assert "viewpoints.png" in pngs and "curves.png" in pngs
    if _has_rasterizer():
        assert "instances.png" in pngs  # renders framed from the camera alone, inputs blank
    assert "metrics.json" not in text.split("<h2>Numbers</h2>")[-1] or "rotation_mean" not in text
    assert "no collection given" in text and "<td>ground-truth cameras</td><td>0</td>" in text


def test_report_of_a_sparse_or_broken_run(fake, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(fake["run"] / "multiplex.json", run / "multiplex.json")
    (run / "log.jsonl").write_text('{"round": 0, "mask": 0.3}\nnot json\n')
    (run / "cameras.json").write_text("{broken")
    page = rep.write_report(run, fake["coll"])
    text = page.read_text()
    assert {p.name for p in _check_pngs(page)} == {"viewpoints.png", "curves.png"}
    assert "cameras.json" in text and "model.npz" in text and "1 unreadable lines" in text
    empty = tmp_path / "empty"
    empty.mkdir()
    page = rep.write_report(empty, tmp_path / "no_such_collection")
    assert page.is_file() and _referenced_pngs(page) == []
    with pytest.raises(FileNotFoundError, match="not a RUN folder"):
        rep.write_report(tmp_path / "nothing_here")
