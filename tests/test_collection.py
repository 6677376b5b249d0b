"""Collections: folder and CUB layouts, conversions, skips with reasons, cameras and splits."""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from deformable.cameras import PixelCamera
from fitter.inputs.collection import (
    CollectionError,
    binarize_mask,
    load_collection,
    read_cameras_json,
    read_cub_sfm,
    to_rgb_float,
    write_cameras_json,
)



def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _ellipse_mask(h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return (((xx - w / 2) / (0.3 * w)) ** 2 + ((yy - h / 2) / (0.3 * h)) ** 2 < 1).astype(np.uint8) * 255


def _make_folder(root: Path) -> dict:
    """A folder collection with every kind of good and bad instance. Returns the expected pixel values."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    H, W = 30, 40
    m = _ellipse_mask(H, W)
    # colour png, written BGR by cv2: pure red in RGB
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200
    cv2.imwrite(str(root / "images/a_rgb.png"), rgb[..., ::-1])
    cv2.imwrite(str(root / "masks/a_rgb.png"), m)
    # jpeg
    cv2.imwrite(str(root / "images/b_jpg.jpg"), np.full((H, W, 3), 128, np.uint8))
    cv2.imwrite(str(root / "masks/b_jpg.png"), m)
    # grayscale
    cv2.imwrite(str(root / "images/c_gray.png"), np.full((H, W), 64, np.uint8))
    cv2.imwrite(str(root / "masks/c_gray.png"), m)
    # RGBA: left half transparent (-> white), right half opaque blue
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., 2] = 255  # blue in RGB order
    rgba[:, W // 2 :, 3] = 255
    cv2.imwrite(str(root / "images/d_rgba.png"), rgba[..., [2, 1, 0, 3]])
    cv2.imwrite(str(root / "masks/d_rgba.png"), m)
    # 16-bit image and 16-bit mask (object > 32767)
    cv2.imwrite(str(root / "images/e_16bit.png"), np.full((H, W, 3), 16384, np.uint16))
    m16 = np.where(m > 0, 40000, 30000).astype(np.uint16)
    cv2.imwrite(str(root / "masks/e_16bit.png"), m16)
    # bad ones
    (root / "images/f_garbage.png").write_bytes(b"this is not a png at all")
    cv2.imwrite(str(root / "masks/f_garbage.png"), m)
    cv2.imwrite(str(root / "images/g_nomask.png"), rgb)
    cv2.imwrite(str(root / "images/h_empty.png"), rgb)
    cv2.imwrite(str(root / "masks/h_empty.png"), np.zeros((H, W), np.uint8))
    cv2.imwrite(str(root / "images/i_size.png"), rgb)
    cv2.imwrite(str(root / "masks/i_size.png"), _ellipse_mask(20, 20))
    cv2.imwrite(str(root / "masks/j_orphan.png"), m)
    (root / "images/notes.txt").write_text("not an image")
    (root / "template.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return {"H": H, "W": W, "mask": m > 127}


GOOD = ["a_rgb", "b_jpg", "c_gray", "d_rgba", "e_16bit"]


@pytest.mark.parametrize("full_check", [True, False])
def test_folder_layout_converts_and_skips_with_reasons(tmp_path, caplog, full_check):
    exp = _make_folder(tmp_path)
    with caplog.at_level(logging.WARNING, logger="fitter.inputs.collection"):
        col = load_collection(tmp_path, full_check=full_check)
    assert col.layout == "folder"
    assert col.template_path == tmp_path / "template.obj"
    reasons = dict(col.skipped)
    # header-only validation cannot see an empty mask; Collection.load reports it instead
    expected = GOOD + (["h_empty"] if not full_check else [])
    assert col.ids == sorted(expected)
    assert "f_garbage.png" in str([k for k in reasons if "f_garbage" in k]) and any(
        "f_garbage.png" in r for r in reasons.values())
    assert any("missing mask" in r and "g_nomask" in r for r in reasons.values())
    assert any("i_size.png" in r and "20x20" in r and "40x30" in r for r in reasons.values())
    assert any("mask without an image" in r for k, r in reasons.items() if "j_orphan" in k)
    assert any("notes.txt" in k for k in reasons)
    if full_check:
        assert any("empty" in r and "h_empty.png" in r for r in reasons.values())
    else:
        with pytest.raises(CollectionError, match="h_empty.png.*empty"):
            col.load("h_empty")
    # every skip was logged
    assert sum("skipping" in r.getMessage() for r in caplog.records) == len(col.skipped)

    a = col.load("a_rgb")
    assert a.image.shape == (exp["H"], exp["W"], 3) and a.image.dtype == np.float32
    np.testing.assert_allclose(a.image[0, 0], [200 / 255, 0, 0], atol=1e-6)  # RGB, not BGR
    assert a.mask.dtype == np.float32 and set(np.unique(a.mask)) == {0.0, 1.0}
    np.testing.assert_array_equal(a.mask > 0.5, exp["mask"])
    np.testing.assert_allclose(col.load("b_jpg").image, 128 / 255, atol=2 / 255)
    g = col.load("c_gray").image
    assert g.shape == (exp["H"], exp["W"], 3)
    np.testing.assert_allclose(g, 64 / 255, atol=1e-6)
    d = col.load("d_rgba").image
    np.testing.assert_allclose(d[:, : exp["W"] // 2], 1.0)  # transparent -> white
    np.testing.assert_allclose(d[:, exp["W"] // 2 :], np.broadcast_to([0.0, 0.0, 1.0], d[:, exp["W"] // 2 :].shape))
    e = col.load("e_16bit")
    np.testing.assert_allclose(e.image, 16384 / 65535, atol=1e-6)
    np.testing.assert_array_equal(e.mask > 0.5, exp["mask"])


def test_conversion_functions():
    assert to_rgb_float(np.full((2, 2, 2), [0, 0], np.uint8)).max() == 1.0  # gray+alpha, alpha 0 -> white
    la = np.zeros((2, 2, 2), np.uint16)
    la[..., 0], la[..., 1] = 0, 65535
    np.testing.assert_allclose(to_rgb_float(la), 0.0)
    np.testing.assert_array_equal(binarize_mask(np.array([[127, 128]], np.uint8)), [[0, 1]])
    np.testing.assert_array_equal(binarize_mask(np.array([[32767, 32768]], np.uint16)), [[0, 1]])
    np.testing.assert_array_equal(binarize_mask(np.array([[0, 1]], np.uint8)), [[0, 1]])  # 0/1 label masks
    rgba = np.zeros((1, 2, 4), np.uint8)
    rgba[0, 1, 3] = 255  # cut-out: constant colour, object in alpha
    np.testing.assert_array_equal(binarize_mask(rgba), [[0, 1]])
    with pytest.raises(ValueError):
        to_rgb_float(np.zeros((2, 2, 5)))


def test_nothing_usable_and_not_a_collection(tmp_path):
    (tmp_path / "c/images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "c/images/x.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(CollectionError, match="no usable instances.*make_masks"):
        load_collection(tmp_path / "c")
    with pytest.raises(CollectionError, match="not a collection"):
        load_collection(tmp_path)
    with pytest.raises(CollectionError, match="not a folder"):
        load_collection(tmp_path / "missing")


def test_cameras_json_roundtrip_and_errors(tmp_path):
    _make_folder(tmp_path)
    cams = {i: PixelCamera(_rot(0.1 * k, 0.2, -0.3 * k), 10.0 + k, np.array([20.0 + k, 15.5])) for k, i in enumerate(GOOD)}
    write_cameras_json(tmp_path / "cameras.json", cams)
    back = read_cameras_json(tmp_path / "cameras.json")
    assert set(back) == set(cams)
    for i in cams:
        np.testing.assert_allclose(back[i].R, cams[i].R, atol=1e-15)
        np.testing.assert_allclose(back[i].t, cams[i].t)
        assert back[i].s == cams[i].s
    col = load_collection(tmp_path)
    assert set(col.cameras) == set(GOOD)

    d = json.loads((tmp_path / "cameras.json").read_text())
    d["c_gray"]["s"] = float("nan")
    (tmp_path / "cameras.json").write_text(json.dumps(d))  # Python writes NaN literally
    with pytest.raises(CollectionError, match="c_gray.*non-finite"):
        load_collection(tmp_path)
    d["c_gray"]["s"] = 3.0
    d["b_jpg"]["t"] = [1.0, float("inf")]
    (tmp_path / "cameras.json").write_text(json.dumps(d))
    with pytest.raises(CollectionError, match="b_jpg.*non-finite"):
        read_cameras_json(tmp_path / "cameras.json")
    d["b_jpg"]["t"] = [1.0, 2.0]
    d["b_jpg"]["focal"] = 480.0                             # a perspective camera (docs/conventions.md#perspective)
    (tmp_path / "cameras.json").write_text(json.dumps(d))
    assert read_cameras_json(tmp_path / "cameras.json")["b_jpg"].focal == 480.0
    d["b_jpg"]["focal"] = -1.0
    (tmp_path / "cameras.json").write_text(json.dumps(d))
    with pytest.raises(CollectionError, match="b_jpg.*focal"):
        read_cameras_json(tmp_path / "cameras.json")
    del d["b_jpg"]["focal"]
    d["a_rgb"]["R"] = np.diag([1.0, 1.0, -1.0]).tolist()  # a reflection
    (tmp_path / "cameras.json").write_text(json.dumps(d))
    with pytest.raises(CollectionError, match="a_rgb.*not a rotation"):
        read_cameras_json(tmp_path / "cameras.json")
    (tmp_path / "cameras.json").write_text("{not json")
    with pytest.raises(CollectionError, match="cameras.json.*invalid JSON"):
        read_cameras_json(tmp_path / "cameras.json")
    bad = {"x": PixelCamera(np.eye(3), float("nan"), np.zeros(2))}
    with pytest.raises(ValueError, match="'x'"):
        write_cameras_json(tmp_path / "out.json", bad)
    assert not (tmp_path / "out.json").exists()


def test_splits_subset_and_split_hint(tmp_path):
    _make_folder(tmp_path)
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["a_rgb", "b_jpg", "f_garbage"], "test": ["c_gray"]}))
    col = load_collection(tmp_path)
    assert col.subset("train") == ["a_rgb", "b_jpg"]  # the skipped one is dropped
    assert col.subset("test") == ["c_gray"]
    assert col.subset(None) == col.subset("all") == col.ids
    with pytest.raises(CollectionError, match="unknown split 'val'.*all, test, train"):
        col.subset("val")
    test_only = load_collection(tmp_path, split_hint="test")
    assert test_only.ids == ["c_gray"] and test_only.splits == {"test": ["c_gray"]}
    with pytest.raises(CollectionError, match="unknown split 'val'"):
        load_collection(tmp_path, split_hint="val")
    with pytest.raises(CollectionError, match="unknown id"):
        col.load("nope")


# ----------------------------------------------------------------------------------------------------------------
# CUB layout
# ----------------------------------------------------------------------------------------------------------------
def _struct_array(rows: list[dict], fields: list[str]) -> np.ndarray:
    arr = np.zeros((len(rows),), dtype=[(f, "O") for f in fields])
    for k, r in enumerate(rows):
        for f in fields:
            arr[k][f] = r[f]
    return arr


def _make_cub(root: Path) -> dict:
    """A tiny CUB tree: 3 train instances (one with a missing image, one with a wrong-size mask), 1 test."""
    rng = np.random.default_rng(0)
    (root / "images/001.Bird").mkdir(parents=True)
    data, sfm = root / "cachedir/cub/data", root / "cachedir/cub/sfm"
    data.mkdir(parents=True)
    sfm.mkdir(parents=True)
    X = np.array([[0.1, -0.3, 0.2]])
    info = {}
    splits = {"train": ["Bird_0001_1", "Bird_0002_2", "Bird_0003_3", "Bird_0005_5"], "test": ["Bird_0004_4"]}
    for split, ids in splits.items():
        images, annos = [], []
        for k, iid in enumerate(ids):
            H, W = 40 + 3 * k, 50 + 2 * k
            rel = f"001.Bird/{iid}.jpg"
            R = _rot(*rng.uniform(-1, 1, 3))
            s = 20.0 + k
            # the SfM camera maps X to the 1-based MATLAB pixel (col 11 + k, row 9): that pixel's centre
            target = np.array([11.0 + k, 9.0])
            trans = target - s * (R @ X[0])[:2]
            mask = np.zeros((H, W), np.uint8)
            mask[8, 10 + k] = 1  # 0-based [row 8, col 10 + k] is MATLAB's (9, 11 + k)
            mask[5:20, 5:25] = 1
            if iid == "Bird_0003_3":
                mask = np.ones((H + 1, W), np.uint8)  # wrong size
            if iid != "Bird_0002_2":  # missing image
                cv2.imwrite(str(root / "images" / rel), np.full((H, W, 3), 90, np.uint8))
            images.append({"rel_path": rel, "mask": mask,
                           "bbox": {"x1": 6.0, "y1": 6.0, "x2": 25.0 + k, "y2": 20.0}})
            annos.append({"rot": R, "scale": s, "trans": trans})
            info[iid] = {"R": R, "s": s, "trans": trans, "X": X, "pixel": (8, 10 + k), "shape": (H, W)}
        scipy.io.savemat(str(data / f"{split}_cub_cleaned.mat"),
                         {"images": _struct_array(images, ["rel_path", "mask", "bbox"])})
        scipy.io.savemat(str(sfm / f"anno_{split}.mat"),
                         {"sfm_anno": _struct_array(annos, ["rot", "scale", "trans"])})
    return info


def test_cub_layout(tmp_path):
    info = _make_cub(tmp_path)
    col = load_collection(tmp_path)
    assert col.layout == "cub"
    assert col.ids == ["Bird_0001_1", "Bird_0004_4", "Bird_0005_5"]
    assert col.splits == {"train": ["Bird_0001_1", "Bird_0005_5"], "test": ["Bird_0004_4"]}
    reasons = dict(col.skipped)
    assert "not found" in reasons["Bird_0002_2"] and "Bird_0002_2.jpg" in reasons["Bird_0002_2"]
    assert "train_cub_cleaned.mat: images[2]" in reasons["Bird_0003_3"] and "is 54x47 but image" in reasons["Bird_0003_3"]
    for iid in col.ids:
        d = info[iid]
        cam = col.cameras[iid]
        np.testing.assert_allclose(cam.t, d["trans"] - 0.5)
        np.testing.assert_allclose(cam.R, d["R"])
        assert cam.s == pytest.approx(d["s"])
        # the point lands on the centre of the 0-based pixel MATLAB calls (row+1, col+1), which is in the mask
        col_row = cam.project(d["X"])[0, :2]
        r, c = d["pixel"]
        np.testing.assert_allclose(col_row, [c + 0.5, r + 0.5], atol=1e-9)
        s = col.load(iid)
        assert s.mask.shape == d["shape"] == s.image.shape[:2]
        assert s.mask[int(col_row[1]), int(col_row[0])] == 1.0
        assert s.mask.sum() == 15 * 20 + (0 if 5 <= c < 25 and 5 <= r < 20 else 1)
        np.testing.assert_allclose(col.bboxes[iid][:2], [5.0, 5.0])
    # a single-entry split (squeeze_me returns a bare struct) and split_hint
    test = load_collection(tmp_path, split_hint="test")
    assert test.ids == ["Bird_0004_4"] and list(test.splits) == ["test"]
    with pytest.raises(CollectionError, match="no val_cub_cleaned.mat"):
        load_collection(tmp_path, split_hint="val")


def test_cub_bad_mat_file(tmp_path):
    _make_cub(tmp_path)
    (tmp_path / "cachedir/cub/data/train_cub_cleaned.mat").write_bytes(b"garbage")
    with pytest.raises(CollectionError, match="train_cub_cleaned.mat.*cannot read"):
        load_collection(tmp_path)


def test_read_real_cub_sfm(need_data):
    path = need_data("cub_sfm", "anno_train.mat")
    cams = read_cub_sfm(path)
    assert len(cams) == 5964
    raw = scipy.io.loadmat(str(path), struct_as_record=False, squeeze_me=True)["sfm_anno"]
    for k in (0, 1234, 5963):
        np.testing.assert_allclose(cams[k].t, np.asarray(raw[k].trans) - 0.5)
        np.testing.assert_allclose(cams[k].R, raw[k].rot)
    R = np.stack([c.R for c in cams])
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # in the SfM frame +Z is up and our image rows grow downward: nearly all CUB birds are photographed upright,
    # so object up must map to image up (negative row direction) for the vast majority
    assert np.mean(R[:, 1, 2] < 0) > 0.9
    assert all(c.s > 0 for c in cams)


def test_real_shoes_collection_loads(need_data):
    root = need_data("collections", "shoes10")
    col = load_collection(root)
    assert len(col.ids) == 10 and not col.skipped and col.cameras == {} and col.splits == {}
    s = col.load(col.ids[0])
    assert s.image.shape == (256, 256, 3) and s.mask.shape == (256, 256) and 0 < s.mask.mean() < 1


def test_exif_orientation_and_duplicate_ids(tmp_path):
    from PIL import Image

    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    # stored 50 wide x 30 high, EXIF says "rotate 90": viewers (and masks drawn on them) see 30 x 50
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.zeros((30, 50, 3), np.uint8)).save(tmp_path / "images/x.jpg", exif=exif.tobytes())
    cv2.imwrite(str(tmp_path / "masks/x.png"), np.full((50, 30), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "images/y.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "images/y.jpg"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "masks/y.png"), np.full((8, 8), 255, np.uint8))
    for full in (True, False):
        col = load_collection(tmp_path, full_check=full)
        assert col.ids == ["x", "y"]
        assert col.load("x").image.shape == (50, 30, 3)
        assert col.image_paths["y"].name == "y.png"
        assert [k for k, _ in col.skipped] == [str(tmp_path / "images/y.jpg")]
