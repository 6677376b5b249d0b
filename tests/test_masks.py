"""Masks from photos: white-background thresholding, GrabCut, and scripts/make_masks.py."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from fitter.inputs.collection import load_collection, read_image, read_mask
from fitter.inputs.masks import default_box, grabcut_mask, binary_iou, white_background_mask

ROOT = Path(__file__).parents[1]


def _on_white(H=120, W=160):
    """A dark ring (an object whose inside shows the white background, like a shoe's opening) with a light
    highlight on it, plus a speck of dirt away from it. Returns (image, expected mask)."""
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot(xx - 80, yy - 60)
    disk = r < 40
    img = np.ones((H, W, 3), np.float32)
    img[disk] = [0.55, 0.35, 0.2]
    img[r < 15] = 1.0  # hole: pure white, enclosed
    img[(np.abs(xx - 70) < 3) & (np.abs(yy - 45) < 3)] = [0.97, 0.97, 0.97]  # near-white highlight
    img[5:7, 5:7] = 0.0  # speck
    rng = np.random.default_rng(0)
    img = np.clip(img + rng.normal(0, 0.01, img.shape), 0, 1).astype(np.float32)  # sensor/JPEG noise
    return img, disk


def test_white_background_fills_holes_and_drops_specks():
    img, expected = _on_white()
    m = white_background_mask(img)
    assert m.dtype == bool and m.shape == expected.shape
    assert m[60, 80] and m[45, 70]  # the enclosed hole and the highlight are filled
    assert not m[5:7, 5:7].any()  # the speck is another component
    assert binary_iou(m, expected) > 0.97
    # uint8 input gives the same mask
    np.testing.assert_array_equal(white_background_mask((img * 255).round().astype(np.uint8)), m)
    # without hole filling the hole would be missing: the test can tell
    raw = (1.0 - img.min(axis=2)) > 0.08
    assert not raw[60, 80]


def test_white_background_on_real_shoes(need_data):
    root = need_data("collections", "shoes10")
    ious, extra = [], []
    for p in sorted((root / "images").iterdir()):
        ours = white_background_mask(read_image(p))
        given = read_mask(root / "masks" / f"{p.stem}.png") > 0.5
        ious.append(binary_iou(ours, given))
        # how far the provided mask reaches beyond ours, in pixels (the provided masks are a little too large)
        d = ndimage.distance_transform_edt(~ours)
        extra.append(float(d[given & ~ours].max()) if (given & ~ours).any() else 0.0)
    print(f"\nshoes10 white-background IoU vs provided masks: mean {np.mean(ious):.4f}, min {np.min(ious):.4f}; "
          f"provided mask beyond ours: max {max(extra):.1f} px")
    assert min(ious) > 0.97 and np.mean(ious) > 0.98


def _textured_scene(H=150, W=200, seed=0):
    rng = np.random.default_rng(seed)
    # textured background: random green/blue-grey blocks plus noise
    blocks = np.kron(rng.uniform(0.2, 0.8, (H // 10 + 1, W // 10 + 1, 3)), np.ones((10, 10, 1)))[:H, :W]
    img = blocks * np.array([0.6, 1.0, 0.9]) + rng.normal(0, 0.05, (H, W, 3))
    yy, xx = np.mgrid[:H, :W]
    obj = ((xx - 105) / 55) ** 2 + ((yy - 80) / 42) ** 2 < 1
    shade = 0.7 + 0.3 * np.cos(xx / 9.0)  # striped, shaded object
    img[obj] = (np.stack([0.9 * shade, 0.2 * shade, 0.1 * shade], -1) + rng.normal(0, 0.04, (H, W, 3)))[obj]
    return np.clip(img, 0, 1).astype(np.float32), obj


def test_grabcut_on_textured_background():
    img, obj = _textured_scene()
    m = grabcut_mask(img)
    iou = binary_iou(m, obj)
    print(f"\nGrabCut IoU (default box): {iou:.3f}")
    assert iou > 0.8
    assert binary_iou(grabcut_mask(img, box=(40, 30, 170, 130)), obj) > 0.8
    assert default_box(150, 200, 0.05) == (10, 8, 190, 142)
    with pytest.raises(ValueError, match="whole image"):
        grabcut_mask(img, box=(0, 0, 200, 150))
    with pytest.raises(ValueError, match="empty"):
        grabcut_mask(img, box=(300, 300, 400, 400))


def test_make_masks_script(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    img, expected = _on_white()
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"images/p{k}.png"), (img[:, :, ::-1] * 255).round().astype(np.uint8))
    (tmp_path / "images/broken.jpg").write_bytes(b"\xff\xd8 truncated nonsense")
    cv2.imwrite(str(tmp_path / "images/blank.png"), np.full((20, 20, 3), 255, np.uint8))
    script = ROOT / "scripts" / "make_masks.py"
    r = subprocess.run([sys.executable, str(script), str(tmp_path), "--mode", "white"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "broken.jpg" in r.stderr and "skipping" in r.stderr
    assert "blank.png" in r.stderr and "no object" in r.stderr
    assert "2 masks written" in r.stdout
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["p0.png", "p1.png"]
    assert binary_iou(read_mask(tmp_path / "masks/p0.png"), expected) > 0.97
    col = load_collection(tmp_path)  # the result is a usable folder collection
    assert col.ids == ["p0", "p1"]

    # GrabCut mode with a box, into another folder (in-process: same main(), no interpreter start-up)
    spec = importlib.util.spec_from_file_location("make_masks", script)
    mm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mm)
    assert mm.main([str(tmp_path / "images"), "--mode", "grabcut", "--box", "30,10,130,110",
                    "--out", str(tmp_path / "gc")]) == 0
    assert binary_iou(read_mask(tmp_path / "gc/p1.png"), expected) > 0.9
    # existing masks are kept unless --overwrite
    assert mm.main([str(tmp_path), "--mode", "white"]) == 0
    assert "0 masks written" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        mm.main([str(tmp_path), "--mode", "grabcut", "--box", "1,2,3"])
    assert e.value.code == 2 and "x1,y1,x2,y2" in capsys.readouterr().err
