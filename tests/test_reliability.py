"""Reliability (issue 16): user errors are one line naming the file, checkpoints cannot be misread, outputs are
whole and finite, implausible inputs are reported, and kills resume to the uninterrupted result.

Everything runs on a tiny collection drawn here (ellipses on a grey ground, an ellipsoid template) with a fit
of a few 16-pixel rounds: the fit need not be good, only the same when interrupted and resumed.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from deformable import atomic
from deformable.cameras import PixelCamera
from deformable.io import save_obj
from deformable.template import TemplateError, icosphere, load_template
from fitter import cli
from fitter.checkpoint import CheckpointError, read_checkpoint, write_checkpoint
from fitter.inputs.collection import CollectionError, load_collection, write_cameras_json
from fitter.config import FitConfig
from fitter.inputs.preprocess import implausible, prepare
from fitter.multiplex import TILTED_MAX_ROLL, TILTED_ROLL_GAIN
from fitter.run import fit_collection

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_config(**kw) -> FitConfig:
    cfg = FitConfig(init_sizes=(16,), init_steps=(2,), coarse_size=16, size=16, rounds=2, prune_round=1,
                    passes_per_round=1, restarts=False, n_modes=2, grow_every=2, grid=(2, 2), prune_to=2,
                    prune_init_to=4, template_subdivisions=1, uv_size=(4, 8), texels=2)
    return dataclasses.replace(cfg, **kw)


def _ellipse(h: int, w: int, cx: float, cy: float, rx: float, ry: float) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return ((xx + 0.5 - cx) / rx) ** 2 + ((yy + 0.5 - cy) / ry) ** 2 < 1


def _template(path: Path, stretch=(1.0, 1.6, 0.8)) -> Path:
    v, f = icosphere(1)
    save_obj(path, v * np.asarray(stretch), f)
    return path


def make_collection(root: Path, n: int = 4) -> Path:
    """n ellipses of different shapes, with masks and ground-truth cameras (any rotation: only read)."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    H, W = 48, 64
    cams = {}
    for k in range(n):
        m = _ellipse(H, W, 30 + 2 * k, 24, 14 + 2 * k, 10)
        img = np.full((H, W, 3), 200, np.uint8)
        img[m] = (40 + 30 * k, 90, 160)
        cv2.imwrite(str(root / "images" / f"i{k}.png"), img)
        cv2.imwrite(str(root / "masks" / f"i{k}.png"), m.astype(np.uint8) * 255)
        cams[f"i{k}"] = PixelCamera(np.eye(3), 10.0, np.array([30.0, 24.0]))
    write_cameras_json(root / "cameras.json", cams)
    _template(root / "template.obj")
    return root


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fit(col: Path, run: Path, cfg: FitConfig | None = None, **kw) -> dict:
    kw = dict(dict(progress=False, report=False, evaluate=False, write_instances=False), **kw)
    return fit_collection(col, run, cfg or tiny_config(), **kw)


@pytest.fixture(scope="module")
def col(tmp_path_factory) -> Path:
    return make_collection(tmp_path_factory.mktemp("col"))


@pytest.fixture(scope="module")
def done(col, tmp_path_factory) -> Path:
    """An uninterrupted tiny fit (the reference every resume is compared with)."""
    run = tmp_path_factory.mktemp("done")
    _fit(col, run, write_instances=True)
    return run


def _cameras(run: Path) -> dict:
    return json.loads((run / "cameras.json").read_text())


def _same_cameras(a: Path, b: Path) -> None:
    ca, cb = _cameras(a), _cameras(b)
    assert ca.keys() == cb.keys()
    for i in ca:
        np.testing.assert_allclose(ca[i]["R"], cb[i]["R"], atol=1e-6)
        np.testing.assert_allclose(ca[i]["t"], cb[i]["t"], atol=1e-5)


# ----------------------------------------------------------------------------------------------------------------
# Fatal user errors: "error: <message naming the file>", exit status 2, no traceback
# ----------------------------------------------------------------------------------------------------------------
def _errors(capsys, rc: int, *names: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("error: ") and "Traceback" not in err, err
    for n in names:
        assert n in err, err
    return err


def test_every_script_reports_a_user_error_in_one_line(tmp_path, capsys, col):
    missing = tmp_path / "nowhere"
    png_obj = tmp_path / "picture.obj"
    cv2.imwrite(str(tmp_path / "p.png"), np.zeros((8, 8, 3), np.uint8))
    png_obj.write_bytes((tmp_path / "p.png").read_bytes())
    _errors(capsys, _script("fit_collection").main([str(missing), "--quiet"]), "nowhere")
    _errors(capsys, _script("fit_collection").main([str(col), "--template", str(png_obj), "--out",
                                                    str(tmp_path / "r"), "--quiet"]), "picture.obj", "PNG image")
    bad_cfg = tmp_path / "cfg.json"
    bad_cfg.write_text("{not json")
    _errors(capsys, _script("fit_collection").main([str(col), "--config", str(bad_cfg)]), "cfg.json")
    _errors(capsys, _script("amortize").main([str(missing), "--quiet"]), "nowhere")
    _errors(capsys, _script("predict").main([str(missing / "x.png"), "--run", str(missing)]), "nowhere")
    _errors(capsys, _script("compare").main([str(col), "--run", str(missing), "--split", "all", "--quiet"]), "nowhere")
    _errors(capsys, _script("evaluate").main([str(missing), str(col), "--quiet"]), "nowhere")
    _errors(capsys, _script("make_masks").main([str(missing), "--mode", "white"]), "nowhere")
    _errors(capsys, _script("make_synthetic").main([str(tmp_path / "o"), "--template", str(png_obj), "--n", "2",
                                                    "--no-sheet"]), "picture.obj")


def test_bugs_keep_their_traceback_and_debug_shows_user_errors_too():
    def bug(argv):
        raise KeyError("a real bug")

    def user(argv):
        raise CollectionError("/x/images: not a folder")

    with pytest.raises(KeyError):
        cli.run(bug, [])
    assert cli.run(user, []) == 2
    with pytest.raises(CollectionError):
        cli.run(user, ["--debug"])


def test_prune_zero_is_a_usage_error(col, capsys):
    with pytest.raises(SystemExit) as e:
        _script("fit_collection").main([str(col), "--prune", "0"])
    assert e.value.code == 2 and "--prune must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        _script("fit_collection").main([str(col), "--roll", "-15"])
    assert e.value.code == 2 and "--roll must be auto or 0 to 180 degrees" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------------------
def test_checkpoint_container_refuses_every_kind_of_damage(tmp_path):
    path = tmp_path / "checkpoint.pt"
    write_checkpoint(path, {"x": torch.arange(1000)}, {"a": 1}, kind="fit")
    good = path.read_bytes()
    d, fp = read_checkpoint(path, "fit", {"a": 1})
    assert torch.equal(d["x"], torch.arange(1000)) and fp == {"a": 1}
    rng = np.random.default_rng(0)
    cases = {"empty": b"", "truncated": good[: len(good) // 2], "random": rng.bytes(5000),
             "flipped": None, "torch zip": None}
    for name, data in cases.items():
        if name == "flipped":
            b = bytearray(good)
            b[-100] ^= 0x01
            data = bytes(b)
        if name == "torch zip":
            torch.save({"x": 1}, path)
            data = path.read_bytes()
        path.write_bytes(data)
        with pytest.raises(CheckpointError, match="checkpoint.pt") as e:
            read_checkpoint(path, "fit", {"a": 1})
        assert "Traceback" not in str(e.value), name
    path.write_bytes(good)
    with pytest.raises(CheckpointError, match="a: checkpoint 1, now 2"):
        read_checkpoint(path, "fit", {"a": 2})
    with pytest.raises(CheckpointError, match="'fit' checkpoint, not a 'amortize'"):
        read_checkpoint(path, "amortize")
    path.unlink()
    path.mkdir()
    with pytest.raises(CheckpointError, match="checkpoint.pt: is a folder"):
        read_checkpoint(path, "fit")


def test_a_damaged_fit_checkpoint_is_an_error_naming_it(col, done, tmp_path, capsys):
    good = (done / "checkpoint.pt").read_bytes()
    run = tmp_path / "run"
    run.mkdir()
    for data in (b"", good[:-10], b"\x00" * 64):
        (run / "checkpoint.pt").write_bytes(data)
        with pytest.raises(CheckpointError, match="checkpoint.pt"):
            _fit(col, run, resume=True)
    (run / "checkpoint.pt").unlink()
    (run / "checkpoint.pt").mkdir()
    with pytest.raises(CheckpointError, match="is a folder"):
        _fit(col, run, resume=True)
    # and through the script: one line
    (run / "checkpoint.pt").rmdir()
    (run / "checkpoint.pt").write_bytes(good[:100])
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(tiny_config().to_json()))
    rc = _script("fit_collection").main([str(col), "--out", str(run), "--config", str(cfg), "--resume", "--quiet",
                                         "--no-report"])
    _errors(capsys, rc, "checkpoint.pt", "truncated")


def test_resume_refuses_another_template_of_the_same_vertex_count(col, done, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((done / "checkpoint.pt").read_bytes())
    other = _template(tmp_path / "other.obj", stretch=(1.0, 1.0, 1.0))
    assert load_template(other, subdivisions=1).n_verts == load_template(col / "template.obj", subdivisions=1).n_verts
    with pytest.raises(CheckpointError, match="template sha256"):
        _fit(col, run, template=other, resume=True)
    with pytest.raises(CheckpointError, match="setting w_mask"):
        _fit(col, run, tiny_config(w_mask=3.0), resume=True)


def test_resume_with_fewer_rounds_is_refused_and_with_as_many_agrees(col, done, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((done / "checkpoint.pt").read_bytes())
    with pytest.raises(CheckpointError, match="done 2 rounds, more than --rounds 1"):
        _fit(col, run, tiny_config(rounds=1), resume=True)
    summary = _fit(col, run, resume=True)
    assert summary["rounds"] == json.loads((run / "config.json").read_text())["rounds"] == 2
    _same_cameras(run, done)


def _kill_on(monkeypatch, module, name: str, when):
    """Make ``module.name`` raise KeyboardInterrupt (a kill) on the calls where ``when(args)`` is true."""
    orig = getattr(module, name)

    def patched(*args, **kw):
        if when(args):
            raise KeyboardInterrupt
        return orig(*args, **kw)

    monkeypatch.setattr(module, name, patched)


def test_kill_during_a_checkpoint_write_or_write_run_resumes_to_the_uninterrupted_result(col, done, tmp_path,
                                                                                         monkeypatch):
    # killed while the last round's checkpoint is written: the previous round's stays and is resumed from
    run = tmp_path / "ckpt"
    calls = []
    _kill_on(monkeypatch, atomic.os, "replace",
             lambda a: str(a[1]).endswith("checkpoint.pt") and (calls.append(1) or len(calls) == 3))
    with pytest.raises(KeyboardInterrupt):
        _fit(col, run, write_instances=True)
    monkeypatch.undo()
    assert not list(run.glob(".*.tmp")) and read_checkpoint(run / "checkpoint.pt", "fit")[0]["round"] == 1
    _fit(col, run, resume=True, write_instances=True)
    _same_cameras(run, done)
    # killed while model.npz is written by write_run: no torn file, and a resume writes the same RUN
    run = tmp_path / "write_run"
    (run / "model").mkdir(parents=True)
    (run / "model" / "model.npz").write_bytes((done / "model" / "model.npz").read_bytes())
    _kill_on(monkeypatch, np, "savez_compressed", lambda a: True)
    with pytest.raises(KeyboardInterrupt):
        _fit(col, run, write_instances=True)
    monkeypatch.undo()
    np.load(run / "model" / "model.npz")["mean"]  # the old file, whole
    _fit(col, run, resume=True, write_instances=True)
    _same_cameras(run, done)
    a, b = np.load(run / "model" / "model.npz"), np.load(done / "model" / "model.npz")
    np.testing.assert_allclose(a["coef"], b["coef"], atol=1e-6)


def test_one_atomic_write_helper():
    """Every output goes through deformable.atomic; no module keeps its own temporary-file-and-rename copy
    (the forbidden-to-edit bench and the compiled rasteriser's loader excepted)."""
    own = []
    for folder in ("fitter", "learn", "scripts", "deformable"):
        for p in (ROOT / folder).glob("*.py"):
            if p.name in ("atomic.py", "rasterizer_compiled.py"):
                continue
            text = p.read_text()
            if "os.replace(" in text or '.tmp"' in text or ".replace(path)" in text:
                own.append(str(p))
    assert not own, own


def test_atomic_write_keeps_the_old_file_when_the_writer_dies(tmp_path):
    path = tmp_path / "a.json"
    atomic.write_json(path, {"v": 1})

    def dies(f):
        f.write(b'{"v": 2, "tor')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic.atomic_write(path, dies)
    assert json.loads(path.read_text()) == {"v": 1} and os.listdir(tmp_path) == ["a.json"]
    with pytest.raises(ValueError):
        atomic.write_json(path, {"v": float("nan")})  # no NaN reaches a JSON output


# ----------------------------------------------------------------------------------------------------------------
# No NaN in any output
# ----------------------------------------------------------------------------------------------------------------
def test_non_finite_state_is_rolled_back_before_writing(col, done, tmp_path, monkeypatch):
    from fitter import optimize

    orig = optimize.CollectionFitter.fit

    def fit_then_diverge(self, *a, **kw):
        st = orig(self, *a, **kw)
        st.instances.coef[1] = float("nan")
        st.multiplex.q[2, 0] = float("nan")
        st.multiplex.s[3] = float("inf")  # every hypothesis of i3
        st.model.tex_mean[0, 0, 0] = float("nan")
        return st

    monkeypatch.setattr(optimize.CollectionFitter, "fit", fit_then_diverge)
    run = tmp_path / "run"
    summary = _fit(col, run, write_instances=True)
    rb = summary["rolled_back"]
    assert rb["instances"] == ["i1"] and rb["hypotheses"] == 1 + 2 and rb["model"] == ["tex_mean"]
    for p in run.rglob("*"):
        if p.suffix in (".json", ".jsonl", ".obj", ".mtl"):
            assert "nan" not in p.read_text().lower() and "inf" not in p.read_text().lower(), p
    z = np.load(run / "model" / "model.npz")
    assert all(np.isfinite(z[k]).all() for k in z.files if z[k].dtype.kind == "f")
    # rolled back to the last finite value (the fit's own, before the injected divergence), not to zeros
    ref = np.load(done / "model" / "model.npz")
    np.testing.assert_allclose(z["coef"][1], ref["coef"][1], atol=1e-6)
    assert json.loads((run / "summary.json").read_text())["rolled_back"]["instances"] == ["i1"]


# ----------------------------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------------------------
def _implausible_collection(root: Path) -> Path:
    make_collection(root)
    H, W = 48, 64
    img = cv2.imread(str(root / "images" / "i0.png"))
    good = cv2.imread(str(root / "masks" / "i0.png"), cv2.IMREAD_GRAYSCALE)
    bad = {
        "all_one": np.full((H, W), 255, np.uint8),
        "inverted": 255 - good,
        "photo": None,
        "one_pixel": np.zeros((H, W), np.uint8),
        "borders": np.pad(np.full((H - 20, W - 20), 255, np.uint8), 10, constant_values=0),
    }
    bad["one_pixel"][20, 30] = 255
    bad["borders"][:, 30:32] = 255
    bad["borders"][22:24, :] = 255  # a cross reaching every border around a block
    for name, m in bad.items():
        cv2.imwrite(str(root / "images" / f"{name}.png"), img)
        if m is None:  # the photo saved as its own mask: a ramp of greys on a mid-grey ground
            photo = np.tile(np.linspace(40, 230, W, dtype=np.uint8), (H, 1))
            cv2.imwrite(str(root / "images" / f"{name}.png"), np.dstack([photo] * 3))
            cv2.imwrite(str(root / "masks" / f"{name}.png"), photo)
        else:
            cv2.imwrite(str(root / "masks" / f"{name}.png"), m)
    cv2.imwrite(str(root / "images" / "tiny.png"), np.zeros((1, 1, 3), np.uint8))
    cv2.imwrite(str(root / "masks" / "tiny.png"), np.full((1, 1), 255, np.uint8))
    return root


def test_implausible_masks_are_reported_skips_unless_kept(tmp_path):
    root = _implausible_collection(tmp_path / "c")
    col = load_collection(root)
    _, skipped = prepare(col, col.ids, size=16, plausibility="skip", progress=False)
    why = {i: r for i, r in skipped}
    assert set(why) == {"all_one", "inverted", "photo", "one_pixel", "borders", "tiny"}, why
    assert "covers 100%" in why["all_one"] and "inverted" in why["inverted"] and "photo" in why["photo"]
    assert "1 object pixels" in why["one_pixel"] and "four image borders" in why["borders"]
    assert "1x1" in why["tiny"] and all("--keep-implausible" in r for r in why.values())
    kept, skipped = prepare(col, col.ids, size=16, plausibility="warn", progress=False)
    assert len(kept.ids) == len(col.ids) and not skipped
    assert implausible(np.pad(np.ones((4, 4)), 20), size=128) is not None  # 4 px across, fitted at 128
    # through a fit: RUN/skipped.json lists them
    run = tmp_path / "run"
    _fit(root, run)
    listed = {e["id"] for e in json.loads((run / "skipped.json").read_text())}
    assert {"all_one", "inverted", "photo", "one_pixel", "borders", "tiny"} <= listed


def test_malformed_cameras_json_warns_and_fits_without_evaluation(col, tmp_path):
    root = tmp_path / "c"
    make_collection(root)
    (root / "cameras.json").write_text("{broken")
    with pytest.raises(CollectionError, match="cameras.json"):
        load_collection(root)  # strict by default: evaluate.py must not score against nothing
    run = tmp_path / "run"
    summary = _fit(root, run, evaluate=True)
    assert "metrics" not in summary and not (run / "metrics.json").exists()
    assert any("cameras.json" in w for w in summary["warnings"])


def _posed_collection(root: Path, roll_deg: float, n: int = 6) -> Path:
    """n masks of a long shape with a raised tail (no silhouette of it is another view's turned in the image), seen
    from grid views of different azimuths and elevations, each turned ``roll_deg`` in the image; the same mesh is
    the template."""
    from deformable.cameras import NDCCameras, multiplex_grid, quat_from_azelcr, quat_mul
    from deformable.rasterizer import soft_rasterize

    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    v, f = icosphere(2)
    v = v * np.array([0.3, 1.0, 0.3])
    v[:, 2] += 1.2 * np.clip(-v[:, 1] - 0.3, 0, None) + 0.8 * np.clip(v[:, 1] - 0.5, 0, None)  # tail up, head up
    save_obj(root / "template.obj", v, f)
    q = multiplex_grid(8, 5, None)[torch.tensor([11, 13, 17, 22, 26, 31, 36, 3])[:n]]
    roll = torch.full((n,), math.radians(roll_deg))
    q = quat_mul(quat_from_azelcr(torch.zeros(n), torch.zeros(n), roll), q)
    cams = NDCCameras(torch.full((n,), 0.6), torch.zeros(n, 2), q)
    verts = torch.tensor(v, dtype=torch.float32)[None].expand(n, -1, -1)
    alpha = soft_rasterize(cams.project(verts), torch.tensor(f), 64, sigma=1e-5).alpha > 0.5
    for k in range(n):
        m = alpha[k].numpy()
        img = np.full((64, 64, 3), 200, np.uint8)
        img[m] = (40 + 20 * k, 90, 160)
        cv2.imwrite(str(root / "images" / f"i{k}.png"), img)
        cv2.imwrite(str(root / "masks" / f"i{k}.png"), m.astype(np.uint8) * 255)
    return root


def test_a_collection_tilted_in_its_images_starts_rolled(tmp_path):
    cfg = tiny_config(grid=(4, 3), prune_init_to=6, size=64)  # the tilt is measured at 64 px
    assert cfg.init_max_roll is None  # decided from the masks, as by default
    upright = _fit(_posed_collection(tmp_path / "upright", 0.0), tmp_path / "run_u", cfg)
    assert upright["init_max_roll"] == 0.0 and upright["median_roll_gain"] < 0.2 * TILTED_ROLL_GAIN
    assert json.loads((tmp_path / "run_u" / "config.json").read_text())["init_max_roll"] == 0.0
    tilted = _fit(_posed_collection(tmp_path / "tilted", 40.0), tmp_path / "run_t", cfg)
    assert tilted["init_max_roll"] == TILTED_MAX_ROLL and tilted["median_roll_gain"] > 2 * TILTED_ROLL_GAIN
    assert json.loads((tmp_path / "run_t" / "config.json").read_text())["init_max_roll"] == TILTED_MAX_ROLL
    assert not any("look tilted" in w for w in tilted.get("warnings", []))
    # with the unrolled grid forced, the run says that the objects look tilted
    kept = _fit(tmp_path / "tilted", tmp_path / "run_0", dataclasses.replace(cfg, init_max_roll=0.0))
    assert kept["init_max_roll"] == 0.0
    assert any("look tilted" in w and "--roll 0" in w for w in kept["warnings"]), kept.get("warnings")


def test_a_split_of_only_missing_ids_says_so(tmp_path):
    root = make_collection(tmp_path / "c")
    (root / "splits.json").write_text(json.dumps({"train": ["gone1", "gone2"], "test": ["i0"]}))
    with pytest.raises(CollectionError, match="split 'train' has no usable instance"):
        _fit(root, tmp_path / "run")


@pytest.mark.parametrize("content, message", [
    ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n", "flat"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "flat"),
])
def test_templates_without_volume_are_refused(tmp_path, content, message):
    path = tmp_path / "sheet.obj"
    path.write_text(content)
    with pytest.raises(TemplateError, match=f"sheet.obj.*{message}"):
        load_template(path)


# ----------------------------------------------------------------------------------------------------------------
# Amortisation: a kill during the final BatchNorm recalibration
# ----------------------------------------------------------------------------------------------------------------
def test_amortize_killed_during_recalibration_resumes_to_it(col, done, tmp_path, monkeypatch):
    from learn import train

    cfg = train.TrainConfig(epochs=2, batch_size=4, size=32, width=8, render_size=0, novel_views=0,
                            bn_recalibrate=1)
    full = train.train_amortized(done, col, tmp_path / "full", cfg, progress=False)
    assert full["last"]["bn_recalibrated"]
    _kill_on(monkeypatch, train, "recalibrate_batchnorm", lambda a: True)
    with pytest.raises(KeyboardInterrupt):
        train.train_amortized(done, col, tmp_path / "part", cfg, progress=False)
    monkeypatch.undo()
    summary = train.train_amortized(done, col, tmp_path / "part", cfg, progress=False, resume=True)
    assert summary["last"]["bn_recalibrated"]
    log = [json.loads(x) for x in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == [0, 1, 2] and log[-1]["bn_recalibrated"]
    a = torch.load(tmp_path / "full" / "weights.pt", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "part" / "weights.pt", weights_only=False)["state_dict"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # a resume after the recalibration does nothing more; a damaged checkpoint is an error naming it
    again = train.train_amortized(done, col, tmp_path / "part", cfg, progress=False, resume=True)
    assert again["last"] == summary["last"]
    (tmp_path / "part" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="checkpoint.pt.*empty"):
        train.train_amortized(done, col, tmp_path / "part", cfg, progress=False, resume=True)


# ----------------------------------------------------------------------------------------------------------------
# Fuzzing: the loaders succeed or raise a cmfit error naming the file
# ----------------------------------------------------------------------------------------------------------------
hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies


def _named(e: Exception, path: Path) -> bool:
    return str(path) in str(e) or path.name in str(e)


@hypothesis.settings(max_examples=25, deadline=None, derandomize=True,
                     suppress_health_check=list(hypothesis.HealthCheck))
@hypothesis.given(image=st.one_of(st.binary(max_size=64), st.tuples(st.integers(1, 12), st.integers(1, 12))),
                  mask=st.one_of(st.binary(max_size=64), st.tuples(st.integers(1, 12), st.integers(1, 12),
                                                                   st.integers(0, 255))),
                  cameras=st.one_of(st.none(), st.binary(max_size=40), st.text(max_size=40)))
def test_fuzz_collection_loader(tmp_path_factory, image, mask, cameras):
    root = tmp_path_factory.mktemp("fz")
    (root / "images").mkdir()
    (root / "masks").mkdir()
    ip, mp = root / "images" / "a.png", root / "masks" / "a.png"
    if isinstance(image, bytes):
        ip.write_bytes(image)
    else:
        cv2.imwrite(str(ip), np.full((*image, 3), 128, np.uint8))
    if isinstance(mask, bytes):
        mp.write_bytes(mask)
    else:
        cv2.imwrite(str(mp), np.full(mask[:2], mask[2], np.uint8))
    if cameras is not None:
        (root / "cameras.json").write_bytes(cameras if isinstance(cameras, bytes) else cameras.encode())
    try:
        col = load_collection(root, ground_truth="warn")
        for i in col.ids:
            col.load(i)
        prepare(col, col.ids, size=16, plausibility="skip", progress=False)
    except CollectionError as e:
        assert str(root) in str(e), e


_obj_line = st.one_of(
    st.builds(lambda x: "v %g %g %g" % x, st.tuples(*[st.one_of(st.floats(-2, 2), st.just(float("nan")))] * 3)),
    st.builds(lambda x: "f %d %d %d" % x, st.tuples(*[st.integers(-2, 9)] * 3)),
    st.text(max_size=12))


@hypothesis.settings(max_examples=25, deadline=None, derandomize=True,
                     suppress_health_check=list(hypothesis.HealthCheck))
@hypothesis.given(content=st.one_of(st.lists(_obj_line, max_size=14).map("\n".join).map(str.encode),
                                    st.binary(max_size=200)),
                  suffix=st.sampled_from([".obj", ".off", ".ply", ".stl"]))
def test_fuzz_template_loader(tmp_path_factory, content, suffix):
    path = tmp_path_factory.mktemp("ft") / f"t{suffix}"
    path.write_bytes(content)
    try:
        t = load_template(path, subdivisions=1)
    except TemplateError as e:
        assert _named(e, path), e
    else:
        assert np.isfinite(t.verts).all() and t.n_faces > 0


def test_an_outline_unlike_every_other_is_flagged_and_views_of_one_shape_are_not():
    """The issue's 'outline far from the collection's typical shape': 12 views of one elongated shape at
    different rolls, sizes and positions, and one cross-shaped mask (of another object)."""
    from fitter.inputs.preprocess import outline_outliers

    S = 64
    yy, xx = torch.meshgrid(torch.arange(S, dtype=torch.float64), torch.arange(S, dtype=torch.float64),
                            indexing="ij")
    masks = []
    g = torch.Generator().manual_seed(0)
    for k in range(12):
        a = float(torch.rand((), generator=g)) * 1.0 - 0.5         # +-30 degrees
        r = 10 + 8 * float(torch.rand((), generator=g))
        cx, cy = 32 + 6 * float(torch.randn((), generator=g)), 32 + 6 * float(torch.randn((), generator=g))
        u = (xx - cx) * math.cos(a) + (yy - cy) * math.sin(a)
        v = -(xx - cx) * math.sin(a) + (yy - cy) * math.cos(a)
        body = (u / r) ** 2 + (v / (0.45 * r)) ** 2 < 1
        head = ((u + r) / (0.35 * r)) ** 2 + ((v + 0.4 * r) / (0.35 * r)) ** 2 < 1
        masks.append((body | head).double())
    cross = (((xx - 32).abs() < 4) & ((yy - 32).abs() < 22)) | (((yy - 32).abs() < 4) & ((xx - 32).abs() < 22))
    masks.append(cross.double())
    out = outline_outliers(torch.stack(masks))
    assert [row for row, _ in out] == [12]
    assert outline_outliers(torch.stack(masks[:12])) == []
    assert outline_outliers(torch.stack(masks[:5])) == []                # too few to tell


def test_a_replaced_template_is_said_in_run_template_json_and_the_report(col, tmp_path):
    # an open box (one face removed) is not a closed surface: the fitter replaces it by its shrink-wrap
    import trimesh
    box = trimesh.creation.box(extents=(1.0, 1.6, 0.8)).subdivide().subdivide()
    box.update_faces(np.arange(len(box.faces)) != 0)
    box.export(tmp_path / "open_box.obj")
    run = tmp_path / "run"
    _fit(col, run, template=tmp_path / "open_box.obj", report=True)
    info = json.loads((run / "template.json").read_text())
    assert info["homogenised"] and info["shrink_wrap"]["mean_dist"] >= 0
    assert any("not a closed genus-0 surface" in n for n in info["notes"]), info["notes"]
    page = (run / "report.html").read_text()
    assert "<h3>template.json</h3>" in page and "not a closed genus-0 surface" in page


def test_a_dense_template_is_fitted_at_the_working_resolution_and_carried_back_to_the_file(col, tmp_path):
    # a closed, symmetric ellipsoid denser than template_max_verts: fitted on its decimated mirror weld at the
    # wrap's resolution (80 faces at tiny_config's level 1), then its own mesh written
    v, f = icosphere(3)                                       # 642 vertices
    save_obj(tmp_path / "dense.obj", v * np.asarray((1.0, 1.6, 0.8)), f)
    run = tmp_path / "run"
    _fit(col, run, tiny_config(template_max_verts=200), template=tmp_path / "dense.obj", write_instances=True,
         file_meshes=True)
    info = json.loads((run / "template.json").read_text())
    assert info["homogenised"] and info["shrink_wrap"] is None and 42 <= info["vertices"] <= 60
    assert any("decimated to 80 faces" in n for n in info["notes"])
    assert any("642 vertices > max_verts=200" in n for n in info["notes"])
    assert info["file_meshes"]["vertices"] == 642 and info["file_meshes"]["max_offset"] < 0.2
    from deformable.io import load_mesh
    from fitter.results.metrics import point_mesh_distance
    for name, working in (("model/mean_file.obj", "model/mean.obj"), ("instances_file/i0.obj", "instances/i0.obj")):
        fv, ff = load_mesh(run / name)
        assert fv.shape == (642, 3) and np.array_equal(ff, f) and np.isfinite(fv).all()
        # the carried file mesh lies around the fitted working surface as the file lies around its wrap
        wv, wf = load_mesh(run / working)
        assert np.abs(point_mesh_distance(fv, wv, wf)).max() <= info["file_meshes"]["max_offset"] + 1e-3
