"""Template file frames (deformable.frame) and the --up / --forward flags end to end."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deformable.cameras import PixelCamera, quat_to_matrix, random_rotation_quats  # noqa: E402
from deformable.frame import AXES, TemplateFrame, frame_rotation  # noqa: E402
from deformable.io import save_obj  # noqa: E402
from deformable.template import load_template  # noqa: E402
from fitter.synthetic.category_suite import SUITE, SuiteSettings, make_category_collection, write_in_frame  # noqa: E402
from fitter.inputs.collection import read_cameras_json  # noqa: E402
from fitter.results.metrics import rotation_errors  # noqa: E402


def test_default_frame_is_identity_and_every_pair_is_a_proper_rotation():
    assert np.array_equal(frame_rotation(), np.eye(3))
    for up in AXES:
        for fwd in AXES:
            if up.lstrip("-") == fwd.lstrip("-"):
                with pytest.raises(ValueError, match="different axes"):
                    frame_rotation(up, fwd)
                continue
            P = frame_rotation(up, fwd)
            assert np.allclose(P @ P.T, np.eye(3)) and np.isclose(np.linalg.det(P), 1.0)
            f = TemplateFrame(up, fwd)
            u = np.zeros(3)
            u["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
            v = np.zeros(3)
            v["xyz".index(fwd[-1])] = -1.0 if fwd.startswith("-") else 1.0
            assert np.array_equal(f.points_from_file(u), [0, 0, 1])    # the file's up is cmfit's +z
            assert np.array_equal(f.points_from_file(v), [0, -1, 0])   # its forward is cmfit's -y


@pytest.mark.parametrize("bad", ["w", "xy", "--x", "", "1"])
def test_unknown_axis_names_are_refused(bad):
    with pytest.raises(ValueError, match="axis must be one of"):
        frame_rotation(bad, "x")


def test_cameras_and_points_convert_exactly_and_project_alike():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    R = quat_to_matrix(random_rotation_quats(1, torch.Generator().manual_seed(1), dtype=torch.float64))[0].numpy()
    cam = PixelCamera(R, 37.0, np.array([60.0, 41.0]))
    for f in (TemplateFrame("y", "z"), TemplateFrame("-x", "y"), TemplateFrame("y", "x")):
        Xf = f.points_to_file(X)
        assert np.array_equal(f.points_from_file(Xf), X)  # a signed permutation: exact
        cam_f = PixelCamera(f.rotation_to_file(cam.R), cam.s, cam.t)
        assert np.allclose(cam_f.project(Xf), cam.project(X), rtol=0, atol=1e-12)  # sums in another order
        assert np.array_equal(f.rotation_from_file(cam_f.R), cam.R)
        assert TemplateFrame.from_json(json.loads(json.dumps(f.to_json()))) == f


def test_a_y_up_template_file_loads_to_the_same_template(tmp_path):
    from deformable.template import icosphere

    v, faces = icosphere(2)
    v = v * np.array([0.5, 1.0, 0.7]) + np.array([0.0, 0.1, 0.05]) * v[:, 1:2] ** 2  # a lopsided ellipsoid
    save_obj(tmp_path / "zup.obj", v, faces)
    f = TemplateFrame("y", "z")
    save_obj(tmp_path / "yup.obj", f.points_to_file(v), faces)
    a = load_template(tmp_path / "zup.obj")
    b = load_template(tmp_path / "yup.obj", frame=f)
    assert np.allclose(a.verts, b.verts, atol=1e-12) and np.array_equal(a.faces, b.faces)
    assert b.frame == f and any("rotated from the file's frame" in n for n in b.notes)
    c = load_template(tmp_path / "yup.obj")  # read as if z-up: a different (wrong) template
    assert not np.allclose(np.ptp(a.verts, 0), np.ptp(c.verts, 0), atol=1e-3)


def test_write_in_frame_turns_template_ground_truth_and_cameras(tmp_path, shared_data):
    cat = next(c for c in SUITE if c.name == "cow")
    col = make_category_collection(cat, tmp_path / "c", SuiteSettings(n=3, size=64))
    before = read_cameras_json(col / "cameras.json")
    f = TemplateFrame("y", "z")
    write_in_frame(col, f)
    after = read_cameras_json(col / "cameras.json")
    for i in before:
        assert np.array_equal(after[i].R, f.rotation_to_file(before[i].R))
    assert json.loads((col / "meta.json").read_text())["frame"]["up"] == "y"


_TINY = {"rounds": 3, "prune_round": 1, "size": 48, "coarse_size": 32, "init_sizes": [32], "init_steps": [4],
         "grid": [4, 3], "prune_init_to": 6, "restarts": False, "n_modes": 2, "initial_modes": 2}


def _script_main(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _fit(col: Path, out: Path, cfg: Path, *flags: str) -> dict:
    main = _script_main("fit_collection")
    assert main([str(col), "--out", str(out), "--config", str(cfg), "--quiet", "--no-report", *flags]) == 0
    return read_cameras_json(out / "cameras.json")


@pytest.mark.slow
def test_fit_of_a_y_up_suite_collection_with_up_y_gives_the_same_cameras(tmp_path, shared_data):
    """The issue's test: a suite collection with its template turned to y-up, fitted with --up y, gives the same
    cameras as in the documented frame (within a degree; here exactly, the rotation being a signed permutation)."""
    cat = next(c for c in SUITE if c.name == "horse")
    base = make_category_collection(cat, tmp_path / "zup", SuiteSettings(n=4, size=64))
    turned = make_category_collection(cat, tmp_path / "yup", SuiteSettings(n=4, size=64))
    f = TemplateFrame("y", "z")
    write_in_frame(turned, f)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(_TINY))
    torch.set_num_threads(1)
    a = _fit(base, tmp_path / "run_zup", cfg)
    b = _fit(turned, tmp_path / "run_yup", cfg, "--up", "y", "--forward", "z")
    ids = sorted(a)
    Rb = np.stack([f.rotation_from_file(b[i].R) for i in ids])
    assert rotation_errors(np.stack([a[i].R for i in ids]), Rb).max() < 1.0
    # the RUN records the frame and its meshes are in the file's frame: they project with the written cameras
    cfg_b = json.loads((tmp_path / "run_yup" / "config.json").read_text())
    assert (cfg_b["up"], cfg_b["forward"]) == ("y", "z")
    assert json.loads((tmp_path / "run_yup" / "template.json").read_text())["frame"]["up"] == "y"
    # both fits score the same against their own ground truth (frame-independent metrics)
    ma = json.loads((tmp_path / "run_zup" / "metrics.json").read_text())["cameras"]
    mb = json.loads((tmp_path / "run_yup" / "metrics.json").read_text())["cameras"]
    for k in ("rotation_mean", "w_az", "w_el"):
        assert mb[k] == pytest.approx(ma[k], abs=1e-6)
    # read as z-up, the same y-up collection fits differently (the frame is not ignored)
    c = _fit(turned, tmp_path / "run_wrong", cfg)
    assert rotation_errors(np.stack([a[i].R for i in ids]), np.stack([c[i].R for i in ids])).mean() > 5.0


def test_fit_collection_refuses_parallel_up_and_forward(tmp_path, capsys):
    main = _script_main("fit_collection")
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--up", "y", "--forward=-y"])  # a value starting with "-" needs the = form
    assert "different axes" in capsys.readouterr().err


def test_frame_warning_flags_a_y_up_car_read_as_z_up_and_not_when_declared():
    from deformable.frame import frame_warning
    from deformable.template import icosphere

    v, _ = icosphere(3)
    v = v * np.array([0.4, 0.3, 1.0])                  # width x, height y, length z: a y-up, z-forward car
    v[:, 1] = np.maximum(v[:, 1], -0.2)                 # flat underside: not mirror-symmetric in y
    v[:, 2] += 0.3 * np.clip(v[:, 1], 0, None) ** 2     # cabin set back: not mirror-symmetric in z
    assert frame_warning(v, TemplateFrame("y", "z")) is None
    msg = frame_warning(v, TemplateFrame())
    assert msg is not None and "--up y --forward z" in msg


def test_a_tilted_suite_row_leans_in_its_images_and_the_fit_rolls_its_starts(tmp_path, shared_data):
    """``horse_tilted`` is the horse under CUB's SfM cameras: its masks match the template's grid views clearly
    better rolled (the upright horse's do not), and a fit left to decide (init_max_roll None) rolls its starts."""
    from fitter.config import FitConfig
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.multiplex import TILTED_MAX_ROLL, TILTED_ROLL_GAIN
    from fitter.optimize import CollectionFitter
    from fitter.synthetic.category_suite import suite_category

    torch.set_num_threads(1)
    tilted = suite_category("horse_tilted", shared_data)
    assert tilted.sfm and tilted.template == suite_category("horse").template
    with pytest.raises(KeyError, match="dog_tilted"):
        suite_category("dog_tilted")
    with pytest.raises(FileNotFoundError, match="cub_sfm"):
        suite_category("horse_tilted", tmp_path)  # no SfM cameras there
    decided = {}
    for cat in (suite_category("horse"), tilted):
        # 128 px: from 64-px images the upright horse measures 0.010 to 0.012, its masks too coarse to say
        root = make_category_collection(cat, tmp_path / cat.name, SuiteSettings(n=12, size=128), shared_data)
        col = load_collection(root)
        data, _ = prepare(col, col.subset("all"), size=128, progress=False)
        cfg = FitConfig(up=cat.up, forward=cat.forward)
        fitter = CollectionFitter(load_template(col.template_path, frame=cfg.template_frame), data, cfg,
                                  progress=False)
        decided[cat.name] = (fitter.tilt, fitter.cfg.init_max_roll)
    assert decided["horse"][0] < 0.2 * TILTED_ROLL_GAIN and decided["horse"][1] == 0.0, decided
    assert decided["horse_tilted"][0] > 2 * TILTED_ROLL_GAIN and decided["horse_tilted"][1] == TILTED_MAX_ROLL, decided


def test_a_close_range_suite_row_is_photographed_in_perspective(tmp_path, shared_data):
    """``car_close`` is the car seen by a pinhole camera whose focal length is the image's longer side: its
    cameras say so, its masks are the perspective projection's (not the weak one's), and its objects stay inside
    the images."""
    import cv2

    from deformable.io import load_mesh
    from fitter.inputs.collection import read_cameras_json
    from fitter.synthetic.category_suite import CLOSE_FOCAL, render_hard, suite_category

    close = suite_category("car_close", shared_data)
    assert close.focal == CLOSE_FOCAL and close.template == suite_category("car").template
    assert suite_category("car").focal is None
    root = make_category_collection(close, tmp_path / "c", SuiteSettings(n=4, size=96), shared_data)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["focal_px"] == CLOSE_FOCAL * 96
    cams = read_cameras_json(root / "cameras.json")
    frame = close.frame
    for i, cam in cams.items():
        assert cam.focal == CLOSE_FOCAL * 96
        V, F = load_mesh(root / "gt" / f"{i}.obj")[:2]
        V = frame.points_from_file(V)
        c = cam.with_rotation(frame.rotation_from_file(cam.R))
        mask = cv2.imread(str(root / "masks" / f"{i}.png"), cv2.IMREAD_GRAYSCALE) > 127
        H, W = mask.shape
        iou = {}
        for name, camera in (("perspective", c), ("weak", PixelCamera(c.R, c.s, c.t))):
            cover = (render_hard(V, F, camera, H, W)[0] >= 0).astype(np.float64)     # as the generator filters
            face = cv2.resize(cover, (W, H), interpolation=cv2.INTER_AREA) > 0.5
            iou[name] = (face & mask).sum() / (face | mask).sum()
        assert iou["perspective"] > 0.99 and iou["weak"] < 0.95, iou
        ys, xs = np.nonzero(mask)
        assert xs.min() > 0 and ys.min() > 0 and xs.max() < W - 1 and ys.max() < H - 1   # inside the image
