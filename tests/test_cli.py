"""Every script's command line -> settings, without running a fit: a ``--config`` file replaces the defaults and
options typed on the command line replace it; the console scripts of pyproject.toml resolve to the scripts' mains."""
from __future__ import annotations

import importlib
import importlib.util
import json
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from fitter import commands as fc
from fitter.config import FitConfig
from learn import commands as lc
from learn.compare import METHODS, CompareConfig
from learn.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]

SCRIPTS = {"fit_collection": "cmfit-fit", "evaluate": "cmfit-evaluate", "make_masks": "cmfit-masks",
           "make_synthetic": "cmfit-synthetic", "amortize": "cmfit-amortize", "predict": "cmfit-predict",
           "compare": "cmfit-compare"}


def _write(path: Path, d: dict) -> Path:
    path.write_text(json.dumps(d))
    return path


def _fit_config(argv: list[str]) -> FitConfig:
    p = fc.fit_parser()
    return fc.fit_config(p.parse_args(argv), p)


def _amortize_config(argv: list[str]) -> TrainConfig:
    return lc.amortize_config(lc.amortize_parser().parse_args(argv))


# ----------------------------------------------------------------------------------------------------------------
# fit_collection.py
# ----------------------------------------------------------------------------------------------------------------
def test_fit_without_options_is_fitconfig_defaults():
    assert _fit_config(["col"]) == FitConfig()


def test_fit_options_set_their_fields():
    cfg = _fit_config(["col", "--grid", "8x1", "--elevation", "20", "--prune", "2", "--size", "96", "--rounds", "7",
                       "--seed", "3", "--up", "y", "--forward", "z", "--no-texture", "--free-texture",
                       "--no-restarts", "--roll", "60"])
    want = FitConfig(grid=(8, 1), elevation=20.0, prune_to=2, size=96, rounds=7, seed=3, up="y", forward="z",
                     texture=False, free_texture=True, restarts=False, init_max_roll=60.0)
    assert cfg == want


def test_roll_auto_overrides_a_config_files_roll(tmp_path):
    f = _write(tmp_path / "c.json", {"init_max_roll": 0.0})
    assert _fit_config(["col", "--config", str(f)]).init_max_roll == 0.0
    assert _fit_config(["col", "--config", str(f), "--roll", "auto"]).init_max_roll is None
    assert _fit_config(["col", "--roll", "AUTO"]) == FitConfig()


def test_focal_option_sets_perspective_cameras_and_refuses_a_bad_length(tmp_path, capsys):
    assert _fit_config(["col"]).focal is None                              # weak perspective by default
    assert _fit_config(["col", "--focal", "512.5"]).focal == 512.5
    f = _write(tmp_path / "c.json", {"focal": 300.0})
    assert _fit_config(["col", "--config", str(f)]).focal == 300.0
    for bad in ("0", "-20", "inf", "wide"):
        with pytest.raises(SystemExit):
            _fit_config(["col", "--focal", bad])
        assert "--focal" in capsys.readouterr().err
    for bad in ("wide", True, -5, float("nan")):      # in a config file: refused by name, not deep in the fit
        with pytest.raises(ValueError, match="focal"):
            FitConfig.from_json({"focal": bad})


def test_fit_config_file_is_kept_where_no_option_is_typed(tmp_path):
    f = _write(tmp_path / "c.json", {"texture": False, "free_texture": True, "restarts": False, "rounds": 5,
                                     "size": 96, "prune_to": 2, "w_mask": 3.0})
    cfg = _fit_config(["col", "--config", str(f)])
    assert (cfg.texture, cfg.free_texture, cfg.restarts, cfg.rounds, cfg.size, cfg.prune_to, cfg.w_mask) == (
        False, True, False, 5, 96, 2, 3.0)
    # an unrelated option leaves the file's texture settings alone (the bug: they were always set)
    assert _fit_config(["col", "--config", str(f), "--seed", "4"]).texture is False


def test_fit_typed_options_beat_the_config_file_even_at_their_defaults(tmp_path):
    d = FitConfig()
    f = _write(tmp_path / "c.json", {"texture": False, "free_texture": True, "restarts": False, "rounds": 5,
                                     "size": 96, "prune_to": 2, "seed": 9, "up": "y", "forward": "z"})
    cfg = _fit_config(["col", "--config", str(f), "--texture", "--no-free-texture", "--restarts",
                       "--rounds", str(d.rounds), "--size", str(d.size), "--prune", str(d.prune_to),
                       "--seed", str(d.seed), "--up", d.up, f"--forward={d.forward}"])
    assert cfg == d


def test_fit_cameras_one_is_the_no_multiplex_preset_and_other_counts_must_match_the_grid(capsys):
    cfg = _fit_config(["col", "--cameras", "1"])
    assert (cfg.grid, cfg.prune_to, cfg.restarts) == ((1, 1), 1, False)
    assert _fit_config(["col", "--cameras", "1", "--restarts"]).restarts is True
    assert _fit_config(["col", "--grid", "4x3", "--cameras", "12"]).grid == (4, 3)
    with pytest.raises(SystemExit) as e:
        _fit_config(["col", "--cameras", "12"])
    assert e.value.code == 2 and "does not match the grid 8x5" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [(["--rounds", "0"], "--rounds must be at least 1"),
                                           (["--up", "z", "--forward", "z"], "--up z --forward z")])
def test_fit_bad_options_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        _fit_config(["col", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_fit_main_passes_its_arguments(monkeypatch, tmp_path, capsys):
    import fitter.run

    seen = {}

    def fake(collection, out, cfg, **kw):
        seen.update(collection=collection, out=out, cfg=cfg, **kw)
        return {"ok": True}

    monkeypatch.setattr(fitter.run, "fit_collection", fake)
    col = tmp_path / "birds"
    assert fc.fit_main([str(col), "--rounds", "3", "--split", "test", "--resume", "--no-instances", "--no-report",
                        "--quiet", "--keep-implausible", "--file-meshes", "--template", "t.obj"]) == 0
    assert seen.pop("out") == tmp_path / "birds_run" and seen.pop("cfg") == FitConfig(rounds=3)
    assert seen == dict(collection=str(col), template="t.obj", split="test", device="cpu", resume=True,
                        write_instances=False, report=False, progress=False, keep_implausible=True, file_meshes=True,
                        dist=None)
    assert f"wrote {tmp_path / 'birds_run'}" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------------------------
# amortize.py
# ----------------------------------------------------------------------------------------------------------------
def test_amortize_without_options_is_trainconfig_defaults():
    assert _amortize_config(["run"]) == TrainConfig()


def test_amortize_options_set_their_fields():
    cfg = _amortize_config(["run", "--epochs", "12", "--batch-size", "4", "--lr", "0.01", "--size", "32",
                            "--width", "16", "--render-size", "0", "--render-samples", "2", "--rotation", "quat",
                            "--uv-residual", "--weights", "w.pt", "--novel-views", "0", "--seed", "5"])
    assert cfg == TrainConfig(epochs=12, batch_size=4, lr=0.01, size=32, width=16, render_size=0, render_samples=2,
                              rotation="quat", uv_residual=True, weights="w.pt", novel_views=0, seed=5)


def test_amortize_typed_options_beat_the_config_file_even_at_their_defaults(tmp_path):
    d = TrainConfig()
    f = _write(tmp_path / "t.json", {"epochs": 240, "lr": 0.01, "uv_residual": True, "seed": 3, "w_cam": 10.0})
    from_file = _amortize_config(["run", "--config", str(f)])
    assert (from_file.epochs, from_file.lr, from_file.uv_residual, from_file.seed, from_file.w_cam) == (
        240, 0.01, True, 3, 10.0)
    cfg = _amortize_config(["run", "--config", str(f), "--epochs", str(d.epochs), "--lr", str(d.lr),
                            "--no-uv-residual", "--seed", str(d.seed)])
    assert (cfg.epochs, cfg.lr, cfg.uv_residual, cfg.seed, cfg.w_cam) == (d.epochs, d.lr, False, d.seed, 10.0)


def test_amortize_main_passes_its_arguments(monkeypatch, capsys):
    import learn.train

    seen = {}

    def fake(run, collection, out, cfg, **kw):
        seen.update(run=run, collection=collection, out=out, cfg=cfg, **kw)
        return {"epochs": cfg.epochs}

    monkeypatch.setattr(learn.train, "train_amortized", fake)
    assert lc.amortize_main(["r", "--collection", "c", "--out", "o", "--epochs", "2", "--val-split", "test",
                             "--resume", "--quiet"]) == 0
    assert seen == dict(run="r", collection="c", out="o", cfg=TrainConfig(epochs=2), device="cpu", resume=True,
                        progress=False, val_split="test", dist=None, checkpoint_seconds=60.0)
    assert json.loads(capsys.readouterr().out) == {"epochs": 2}


# ----------------------------------------------------------------------------------------------------------------
# compare.py, predict.py, evaluate.py
# ----------------------------------------------------------------------------------------------------------------
def test_compare_config():
    assert lc.compare_config(lc.compare_parser().parse_args(["col", "--run", "r"])) == CompareConfig()
    a = lc.compare_parser().parse_args(["col", "--run", "r", "--split", "all", "--methods", METHODS[0],
                                        "--refine-rounds", "3", "--refine-passes", "2", "--hypotheses", "6",
                                        "--predicted", "1", "--refine-codes", "predicted", "--optimize-rounds", "4",
                                        "--render-size", "64"])
    assert lc.compare_config(a) == CompareConfig(split="all", methods=(METHODS[0],), refine_rounds=3, refine_passes=2,
                                                 hypotheses=6, predicted=1, refine_codes="predicted", render_size=64,
                                                 optimize_overrides={"rounds": 4})


def test_predict_main_passes_its_arguments(monkeypatch, capsys):
    import learn.inference

    seen = {}

    def fake(image, run, mask, out, refine, weights, device, box=None):
        seen.update(image=image, run=run, mask=mask, out=out, refine=refine, weights=weights, device=device, box=box)
        return {"done": 1}

    monkeypatch.setattr(learn.inference, "predict_file", fake)
    assert lc.predict_main(["im.jpg", "--run", "r", "--box", "1", "2", "30", "40", "--refine", "5"]) == 0
    assert seen == dict(image="im.jpg", run="r", mask=None, out=None, refine=5, weights=None, device="cpu",
                        box=[1.0, 2.0, 30.0, 40.0])
    assert json.loads(capsys.readouterr().out) == {"done": 1}


def test_evaluate_main_passes_its_arguments(monkeypatch, tmp_path, capsys):
    import fitter.results.evaluate

    seen = {}

    def fake(run, collection, split, **kw):
        seen.update(run=run, collection=collection, split=split, **kw)
        return {"n": 1}

    monkeypatch.setattr(fitter.results.evaluate, "evaluate_run", fake)
    monkeypatch.setattr(fitter.results.evaluate, "format_report", lambda r: "REPORT")
    out = tmp_path / "m.json"
    assert fc.evaluate_main(["r", "c", "--split", "test", "--render-size", "48", "--samples", "10",
                             "--pck-alpha", "0.2", "--quiet", "--out", str(out)]) == 0
    assert seen == dict(run=Path("r"), collection=Path("c"), split="test", render_size=48, n_samples=10,
                        progress=False, pck_alpha=0.2)
    assert json.loads(out.read_text()) == {"n": 1} and "REPORT" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------------------------
# make_masks.py, make_synthetic.py
# ----------------------------------------------------------------------------------------------------------------
def test_masks_folders(tmp_path):
    (tmp_path / "col" / "images").mkdir(parents=True)
    (tmp_path / "loose").mkdir()
    col = tmp_path / "col"
    assert fc.masks_folders(col, None) == (col / "images", col / "masks")
    assert fc.masks_folders(col / "images", None) == (col / "images", col / "masks")
    assert fc.masks_folders(tmp_path / "loose", None) == (tmp_path / "loose", tmp_path / "loose" / "masks")
    assert fc.masks_folders(col, tmp_path / "m") == (col / "images", tmp_path / "m")
    with pytest.raises(fc.cli.UsageError, match="not a folder"):
        fc.masks_folders(tmp_path / "nowhere", None)


def test_masks_main_passes_grabcut_options(monkeypatch, tmp_path):
    import fitter.inputs.masks

    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.full((20, 30, 3), 128, np.uint8))
    seen = {}

    def fake(image, box=None, iters=5, margin=0.05):
        seen.update(shape=image.shape, box=box, iters=iters, margin=margin)
        return np.ones(image.shape[:2], bool)

    monkeypatch.setattr(fitter.inputs.masks, "grabcut_mask", fake)
    assert fc.masks_main([str(tmp_path), "--mode", "grabcut", "--box", "1,2,20,15", "--iters", "3",
                          "--margin", "0.1"]) == 0
    assert seen == dict(shape=(20, 30, 3), box=(1, 2, 20, 15), iters=3, margin=0.1)
    assert (tmp_path / "masks" / "a.png").is_file()


def test_synthetic_main_passes_its_arguments(monkeypatch, tmp_path):
    import fitter.synthetic

    seen = {}

    def fake(out, cfg, sheet=True):
        seen.update(out=out, cfg=cfg, sheet=sheet)
        keys = ("category", "sample", "render", "write", "total")
        return {"out": str(out), "ids": [], "seconds": dict.fromkeys(keys, 0.0)}

    monkeypatch.setattr(fitter.synthetic, "make_collection", fake)
    main = fc.synthetic_main
    assert main([str(tmp_path / "o"), "--n", "30", "--seed", "7", "--size", "200", "150", "--no-sheet"]) == 0
    cfg = seen["cfg"]
    assert (cfg.n, cfg.n_test, cfg.seed, cfg.template, cfg.cameras_from) == (30, 5, 7, None, None)
    assert cfg.camera.width == (200, 200) and cfg.camera.height == (150, 150) and seen["sheet"] is False
    assert main([str(tmp_path / "o"), "--n", "120", "--size", "100", "200", "80", "90"]) == 0
    assert seen["cfg"].n_test == 20 and seen["cfg"].camera.width == (100, 200) and seen["cfg"].camera.height == (80, 90)
    for argv in (["--template", str(tmp_path / "missing.obj")], ["--n", "3", "--test", "4"], ["--size", "1", "2", "3"],
                 ["--size", "8", "100"]):
        with pytest.raises(SystemExit):
            main([str(tmp_path / "o"), *argv])


# ----------------------------------------------------------------------------------------------------------------
# console scripts and scripts/*.py
# ----------------------------------------------------------------------------------------------------------------
def test_every_script_has_a_console_script_that_resolves_to_its_main():
    entry_points = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(entry_points) == set(SCRIPTS.values())
    assert sorted(p.stem for p in (ROOT / "scripts").glob("*.py")) == sorted(SCRIPTS)
    for script, name in SCRIPTS.items():
        module, _, attr = entry_points[name].partition(":")
        main = getattr(importlib.import_module(module), attr)
        assert callable(main)
        spec = importlib.util.spec_from_file_location(f"cli_script_{script}", ROOT / "scripts" / f"{script}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        assert mod.main is main, script


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_of_every_script(name, monkeypatch, capsys):
    spec = importlib.util.spec_from_file_location(f"cli_help_{name}", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(sys, "argv", [f"{name}.py", "--help"])
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0 and "usage:" in capsys.readouterr().out
