"""evaluate_run / scripts/evaluate.py on a tiny collection built here, with masks from an independent polygon fill."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from deformable.cameras import PixelCamera, quat_from_axis_angle, quat_to_matrix, random_rotation_quats
from fitter.results import evaluate as E

pytest.importorskip("deformable.rasterizer", reason="deformable/rasterizer.py (soft_rasterize) is not available")

ROOT = Path(__file__).resolve().parents[1]


def _fill_silhouette(verts: np.ndarray, faces: np.ndarray, cam: PixelCamera, hw: tuple[int, int]) -> np.ndarray:
    """Hard silhouette: uint8 255 where a pixel centre (j + 0.5, i + 0.5) lies in some projected triangle."""
    tri = cam.project(verts)[:, :2][faces]  # (F, 3, 2)
    H, W = hw
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    P = np.stack((jj.ravel(), ii.ravel()), axis=1)  # (HW, 2)
    a, b, c = tri[:, None, 0], tri[:, None, 1], tri[:, None, 2]

    def cross(u, w):
        return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]

    area = cross(b - a, c - a)
    keep = np.abs(area[:, 0]) > 1e-12
    w1 = cross(P - a, c - a)[keep] / area[keep]
    w2 = cross(b - a, P - a)[keep] / area[keep]
    inside = ((w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)).any(axis=0)
    return (inside.reshape(H, W) * 255).astype(np.uint8)


def _rz(deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle((0.0, 0.0, 1.0), torch.tensor(math.radians(deg), dtype=torch.float64))).numpy()


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(str(path))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 3-instance collection (non-square images, ellipsoids, random views) and a perfect run on it."""
    root = tmp_path_factory.mktemp("eval")
    coll, run = root / "coll", root / "run"
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v0, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    _write_obj(coll / "template.obj", v0, f)
    R = quat_to_matrix(random_rotation_quats(3, torch.Generator().manual_seed(0), dtype=torch.float64)).numpy()
    sizes = [(90, 120), (120, 80), (64, 64)]
    axes = [(1.0, 0.6, 0.4), (0.5, 1.2, 0.7), (0.8, 0.8, 1.1)]
    gt, meshes = {}, {}
    for k in range(3):
        i = f"b{k}"
        H, W = sizes[k]
        v = v0 * np.asarray(axes[k])
        cam = PixelCamera(R[k], 0.3 * min(H, W), np.array([0.55 * W, 0.45 * H]))
        mask = _fill_silhouette(v, f, cam, (H, W))
        (coll / "images").mkdir(parents=True, exist_ok=True)
        (coll / "masks").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(coll / "images" / f"{i}.png"), np.full((H, W, 3), 128, np.uint8))
        cv2.imwrite(str(coll / "masks" / f"{i}.png"), mask)
        _write_obj(coll / "gt" / f"{i}.obj", v, f)
        _write_obj(run / "instances" / f"{i}.obj", v, f)
        gt[i], meshes[i] = cam, (v, f)
    (coll / "cameras.json").write_text(json.dumps({k: c.to_json() for k, c in gt.items()}))
    (coll / "splits.json").write_text(json.dumps({"train": ["b0", "b1"], "test": ["b2"]}))
    (run / "cameras.json").write_text(json.dumps({k: c.to_json() for k, c in gt.items()}))
    return {"coll": coll, "run": run, "gt": gt, "meshes": meshes, "template": (v0, f), "root": root}


def test_canvas_ndc_matches_pixels():
    cam = PixelCamera(_rz(20.0), 40.0, np.array([70.0, 30.0]))
    X = np.random.default_rng(0).normal(size=(10, 3))
    ndc = cam.project_canvas_ndc(X, 120.0)
    np.testing.assert_allclose((ndc[:, :2] + 1) * 120.0 / 2, cam.project(X)[:, :2], atol=1e-12)


def test_render_matches_polygon_fill(tiny):
    for i, cam in tiny["gt"].items():
        mask = cv2.imread(str(tiny["coll"] / "masks" / f"{i}.png"), cv2.IMREAD_GRAYSCALE)
        alpha = E.render_silhouette(*tiny["meshes"][i], cam, mask.shape)
        assert alpha.shape == mask.shape
        inter = np.logical_and(alpha > 0.5, mask > 127).sum()
        union = np.logical_or(alpha > 0.5, mask > 127).sum()
        assert inter / union > 0.97, i


def test_resample_mask_point_samples_pixel_centres():
    m = np.zeros((90, 120), np.float32)
    m[20:60, 30:100] = 1
    small = E.resample_mask(m, 40)  # S = 120, 3 original pixels per render pixel: samples rows/cols 1, 4, 7, ...
    assert small.shape == (30, 40)
    expected = m[1::3, 1::3]
    np.testing.assert_array_equal(small, expected)
    assert small.sum() * 9 == pytest.approx(m.sum(), rel=0.05)
    np.testing.assert_array_equal(E.resample_mask(m, None), m)
    np.testing.assert_array_equal(E.resample_mask(m, 500), m)  # capped at S


def test_perfect_run(tiny):
    r = E.evaluate_run(tiny["run"], tiny["coll"], "all", progress=False, n_samples=1000)
    assert r["n_split"] == 3 and r["n_fitted"] == 3 and r["skipped"] == {}
    c = r["cameras"]
    assert c["n"] == 3 and c["missing"] == 0 and c["rotation_mean"] < 1e-5 and c["w_az"] == 0.0
    assert c["entropy_pred"] == pytest.approx(math.log(3))
    assert r["masks"]["n"] == 3 and r["masks"]["soft"] > 0.95 and r["masks"]["hard"] > 0.97
    s = r["shape"]
    assert s["n"] == 3 and s["mean"] < 1e-9 and s["extent_from"] == "template"
    assert s["extent"] == pytest.approx(2.0, rel=1e-3) and s["template_mean"] > 0.05
    json.dumps(r)  # JSON-serialisable


def test_shape_error_moves_the_fitted_meshes_into_the_file_units(tiny, tmp_path):
    """A RUN's meshes are in the template's units about its centre (RUN/template.json): the shape error puts them
    back where the ground truth is, and without template.json compares them as they are."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny["run"], run)
    scale, centre = 1.7, np.array([0.05, -0.2, 0.3])
    for i, (v, f) in tiny["meshes"].items():
        _write_obj(run / "instances" / f"{i}.obj", scale * (v - centre), f)
    (run / "template.json").write_text(json.dumps({"scale": scale, "centre": centre.tolist()}))
    s = E.evaluate_run(run, tiny["coll"], "all", progress=False, n_samples=1000)["shape"]
    assert s["file_units"] and s["mean"] < 1e-9
    (run / "template.json").unlink()
    s = E.evaluate_run(run, tiny["coll"], "all", progress=False, n_samples=1000)["shape"]
    assert not s["file_units"] and s["mean"] > 0.05


def test_reduced_render_size(tiny):
    r = E.evaluate_run(tiny["run"], tiny["coll"], "all", render_size=48, progress=False, n_samples=1000)
    assert r["masks"]["soft"] > 0.85 and r["masks"]["hard"] > 0.85


def test_perturbed_run_and_missing_instance(tiny):
    run = tiny["root"] / "run_perturbed"
    gt = tiny["gt"]
    # 30 degrees about the viewing axis; b2 not fitted; every instance mesh is the undeformed template.
    pred = {i: PixelCamera(_rz(30.0) @ c.R, c.s, c.t) for i, c in gt.items() if i != "b2"}
    run.mkdir()
    (run / "cameras.json").write_text(json.dumps({k: c.to_json() for k, c in pred.items()}))
    for i in gt:
        _write_obj(run / "instances" / f"{i}.obj", *tiny["template"])
    r = E.evaluate_run(run, tiny["coll"], "all", progress=False, n_samples=1000)
    c = r["cameras"]
    assert c["n"] == 2 and c["missing"] == 1
    assert c["rotation_mean"] == pytest.approx(30.0, abs=1e-6) and c["rotation_median"] == pytest.approx(30.0, abs=1e-6)
    assert r["masks"]["n"] == 2 and r["masks"]["soft"] < 0.9
    s = r["shape"]
    # b2 has a GT mesh but no camera, so no fitted mesh is scored for it; the baseline covers the same b0, b1.
    assert s["n"] == 2 and s["template_n"] == 2 and s["template_mean"] > 0
    assert s["mean"] == pytest.approx(s["template_mean"], rel=1e-6)  # the fitted meshes are the template
    from fitter.results.metrics import shape_error
    expected = [shape_error(*tiny["template"], *tiny["meshes"][i], n_samples=1000, extent=s["extent"]) for i in ("b0", "b1")]
    assert s["mean"] == pytest.approx(np.mean(expected), rel=1e-6)  # OBJ text rounding


def test_split(tiny):
    r = E.evaluate_run(tiny["run"], tiny["coll"], "test", progress=False, n_samples=1000)
    assert r["n_split"] == 1 and r["cameras"]["n"] == 1 and r["masks"]["n"] == 1 and r["shape"]["n"] == 1


def test_run_without_cameras_is_a_clear_error(tiny, tmp_path):
    with pytest.raises(E.EvaluationError, match="cameras.json"):
        E.evaluate_run(tmp_path, tiny["coll"], progress=False)


def _script_main():
    spec = importlib.util.spec_from_file_location("evaluate_script", ROOT / "scripts" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_script(tiny, tmp_path, capsys):
    main = _script_main()
    out = tmp_path / "m.json"
    assert main([str(tiny["run"]), str(tiny["coll"]), "--split", "train", "--out", str(out), "--quiet", "--samples", "500"]) == 0
    assert "rotation error" in capsys.readouterr().out
    m = json.loads(out.read_text())
    assert m["n_split"] == 2 and m["cameras"]["rotation_mean"] < 1e-5 and m["masks"]["n"] == 2
    assert main([str(tmp_path), str(tiny["coll"]), "--quiet"]) == 2
    assert "cameras.json" in capsys.readouterr().err


def test_collection_without_ground_truth(tiny, tmp_path):
    import shutil

    coll = tmp_path / "plain"
    shutil.copytree(tiny["coll"] / "images", coll / "images")
    shutil.copytree(tiny["coll"] / "masks", coll / "masks")
    r = E.evaluate_run(tiny["run"], coll, "all", progress=False)
    assert r["cameras"] is None and r["shape"] is None
    assert r["masks"]["n"] == 3 and r["masks"]["hard"] > 0.97  # masks need no ground-truth cameras
    assert "no ground truth" in E.format_report(r)


def test_metrics_does_not_import_evaluate():
    """fitter.results.evaluate builds on fitter.results.metrics, never the other way round (no import circle)."""
    import subprocess
    import sys

    code = "import sys, fitter.results.metrics; print('fitter.results.evaluate' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
