"""Square crops as exact similarities: image content, cameras, fill, distance transforms, batches."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deformable.cameras import CropTransform, PixelCamera
from fitter.inputs.collection import CollectionError, load_collection
from fitter.inputs.preprocess import (
    PreparedBatch,
    crop_image,
    crop_image_reference,
    mask_bbox,
    mask_distance_transform,
    prepare,
    square_crop,
)

# A linear image f(col, row) in continuous coordinates, sampled at pixel centres: bilinear interpolation and box
# averaging reproduce it exactly, so a crop's content can be checked against f at the mapped positions.
COEF = np.array([[0.002, 0.001, 0.1], [-0.001, 0.003, 0.3], [0.0015, -0.0012, 0.6]])  # per channel (a, b, c)


def _linear_image(H: int, W: int) -> np.ndarray:
    col, row = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return np.stack([a * col + b * row + c for a, b, c in COEF], -1).astype(np.float32)


def _f(pts: np.ndarray) -> np.ndarray:
    """(..., 2) continuous (col, row) -> (..., 3) the linear image's value."""
    return np.stack([a * pts[..., 0] + b * pts[..., 1] + c for a, b, c in COEF], -1)


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    return (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Sample an (H, W, C) image at continuous (col, row) points (pixel centres at j + 0.5)."""
    x, y = pts[:, 0] - 0.5, pts[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - ax) * (1 - ay) * img[y0, x0] + ax * (1 - ay) * img[y0, x0 + 1]
            + (1 - ax) * ay * img[y0 + 1, x0] + ax * ay * img[y0 + 1, x0 + 1])


def test_square_crop_geometry():
    mask = np.zeros((50, 80))
    mask[10:30, 20:60] = 1  # w = 40, h = 20
    np.testing.assert_array_equal(mask_bbox(mask), [20, 10, 60, 30])
    c = square_crop(mask, padding=0.1, size=64)
    assert c.side == pytest.approx(40 * 1.2) and c.size == 64
    assert c.x0 + c.side / 2 == pytest.approx(40.0) and c.y0 + c.side / 2 == pytest.approx(20.0)
    assert square_crop([20, 10, 60, 30], padding=0.1, size=64) == c
    tight = square_crop(mask, padding=0.0, size=40)
    np.testing.assert_allclose(tight.to_crop(np.array([[20.0, 10.0], [60.0, 30.0]])), [[0, 10], [40, 30]])
    with pytest.raises(ValueError, match="empty"):
        square_crop(np.zeros((5, 5)))


@pytest.mark.parametrize("size", [160, 48])  # zoom > 1 (plain bilinear) and zoom < 1 (supersampled area path)
def test_crop_content_and_camera_are_exact(size):
    H, W = 120, 170
    img = _linear_image(H, W)
    cam = PixelCamera(_rot(0.3, -0.7, 0.2), 25.0, np.array([81.3, 57.9]))
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (50, 3))
    P = cam.project(X)[:, :2]  # original pixels
    crop = square_crop(np.array([P[:, 0].min(), P[:, 1].min(), P[:, 0].max(), P[:, 1].max()]), padding=0.05, size=size)
    assert 0 < crop.x0 and crop.x0 + crop.side < W and 0 < crop.y0 and crop.y0 + crop.side < H  # all inside
    out = crop_image(img, crop, fill=1.0)
    assert out.shape == (size, size, 3) and out.dtype == np.float32

    # content: every crop pixel centre shows the original at its mapped position
    centres = np.arange(size) + 0.5
    g = np.stack(np.meshgrid(centres, centres), -1)
    np.testing.assert_allclose(out, _f(crop.to_original(g)), atol=2e-5)

    # cameras: the NDC camera of the crop projects the points onto the crop pixels showing them
    s, t, q = crop.camera_to_ndc(cam)
    from deformable.cameras import NDCCameras
    cam_ndc = NDCCameras(torch.tensor([s], dtype=torch.float64), torch.as_tensor(t)[None], torch.as_tensor(q)[None])
    ndc = cam_ndc.project(torch.as_tensor(X))[0, :, :2].numpy()
    crop_px = (ndc + 1.0) * size / 2.0
    np.testing.assert_allclose(crop_px, crop.to_crop(P), atol=1e-9)
    np.testing.assert_allclose(_bilinear(out, crop_px), _f(P), atol=2e-5)
    back = crop.camera_from_ndc(s, t, q)
    np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
    np.testing.assert_allclose(back.t, cam.t, atol=1e-9)
    assert back.s == pytest.approx(cam.s, rel=1e-12)


def test_crop_nonsquare_image_border_fill():
    H, W = 60, 140
    img = _linear_image(H, W)
    mask = np.zeros((H, W), np.float32)
    mask[2:58, 0:30] = 1  # touches the left border; the square crop (side 61.6) reaches past three borders
    crop = square_crop(mask, padding=0.05, size=62)
    assert crop.x0 < 0 and crop.y0 < 0 and crop.y0 + crop.side > H
    out_img = crop_image(img, crop, fill=1.0)
    out_msk = crop_image(mask, crop, fill=0.0)
    assert out_msk.shape == (62, 62)
    centres = np.arange(62) + 0.5
    orig = crop.to_original(np.stack(np.meshgrid(centres, centres), -1))
    # pixels whose bilinear footprint is wholly outside get the fill, wholly inside get the image
    outside = (orig[..., 0] <= -0.5) | (orig[..., 1] <= -0.5) | (orig[..., 1] >= H + 0.5)
    inside = (orig[..., 0] >= 0.5) & (orig[..., 1] >= 0.5) & (orig[..., 1] <= H - 0.5)
    assert outside.sum() > 50 and inside.sum() > 1000
    np.testing.assert_allclose(out_img[outside], 1.0)
    np.testing.assert_allclose(out_msk[outside], 0.0)
    np.testing.assert_allclose(out_img[inside], _f(orig[inside]), atol=2e-5)
    # the fast warp equals the slow per-pixel reference (zoom >= 1, no supersampling)
    np.testing.assert_allclose(out_img, crop_image_reference(img, crop, 1.0), atol=1e-5)
    np.testing.assert_allclose(out_msk, crop_image_reference(mask, crop, 0.0), atol=1e-5)


def test_mask_distance_transform_matches_brute_force():
    rng = np.random.default_rng(1)
    S = 24
    m = (rng.uniform(size=(S, S)) < 0.05).astype(np.float32)
    m[3, 4] = 0.7  # soft pixel above the 0.5 threshold counts as object
    m[10, 10] = 0.3  # below: outside
    dt = mask_distance_transform(m)
    inside = np.argwhere(m >= 0.5)
    for i, j in [(0, 0), (10, 10), (23, 5), (12, 17)]:
        exp = 0.0 if m[i, j] >= 0.5 else np.sqrt(((inside - [i, j]) ** 2).sum(1)).min() / S
        assert dt[i, j] == pytest.approx(exp, abs=1e-6)
    assert (dt[m >= 0.5] == 0).all()
    ref = mask_distance_transform(m, threshold=1.0)  # reference EDT(1 - S): the soft pixel is outside
    assert ref[3, 4] > 0
    tt = mask_distance_transform(torch.from_numpy(np.stack([m, m])))
    assert isinstance(tt, torch.Tensor) and tt.shape == (2, S, S)
    np.testing.assert_allclose(tt[1].numpy(), dt)
    with pytest.raises(ValueError, match="no object"):
        mask_distance_transform(np.zeros((4, 4)))


def _make_collection(root: Path, n: int = 4, bad_mask: str | None = None) -> None:
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rng = np.random.default_rng(2)
    for k in range(n):
        H, W = 90 + 10 * k, 130 - 5 * k
        img = (rng.uniform(size=(H, W, 3)) * 255).astype(np.uint8)
        m = np.zeros((H, W), np.uint8)
        m[10 + k : 60 + k, 20 : 70 + 3 * k] = 255
        cv2.imwrite(str(root / f"images/i{k}.png"), img)
        cv2.imwrite(str(root / f"masks/i{k}.png"), np.zeros_like(m) if f"i{k}" == bad_mask else m)


def test_prepare_and_batch_ops(tmp_path):
    _make_collection(tmp_path, bad_mask="i2")
    col = load_collection(tmp_path, full_check=False)  # header checks only: the empty mask passes
    assert "i2" in col.ids
    batch, skipped = prepare(col, col.ids, size=32, padding=0.05, progress=False)
    assert [i for i, _ in skipped] == ["i2"] and "empty" in skipped[0][1] and "i2.png" in skipped[0][1]
    assert isinstance(batch, PreparedBatch)
    assert batch.ids == ["i0", "i1", "i3"] and batch.size == 32 and len(batch) == 3
    assert batch.images.shape == (3, 3, 32, 32) and batch.masks.shape == batch.dts.shape == (3, 32, 32)
    for t in (batch.images, batch.masks, batch.dts):
        assert t.dtype == torch.float32 and t.device.type == "cpu"
    assert 0 <= batch.images.min() and batch.images.max() <= 1
    assert 0 <= batch.masks.min() and batch.masks.max() <= 1
    assert ((batch.masks > 0) & (batch.masks < 1)).any()  # soft borders kept
    # crops agree with the samples: each crop is the square around the mask box, resampled content matches
    for k, iid in enumerate(batch.ids):
        s = col.load(iid)
        c = batch.crops[k]
        assert c == square_crop(s.mask, 0.05, 32)
        np.testing.assert_allclose(batch.images[k].permute(1, 2, 0).numpy(), crop_image(s.image, c, 1.0), atol=1e-6)
        np.testing.assert_allclose(batch.dts[k].numpy(), mask_distance_transform(batch.masks[k].numpy()))

    half = batch.at_size(16)
    assert half.size == 16 and all(c.size == 16 and c.side == d.side for c, d in zip(half.crops, batch.crops))
    np.testing.assert_allclose(half.masks.numpy(), F.avg_pool2d(batch.masks[:, None], 2)[:, 0].numpy(), atol=1e-7)
    np.testing.assert_allclose(half.dts.numpy(), mask_distance_transform(half.masks.numpy()), atol=1e-7)
    # downsampling the prepared crops is close to preparing at the lower size directly (same windows)
    direct, _ = prepare(col, batch.ids, size=16, padding=0.05, progress=False)
    assert (half.masks - direct.masks).abs().mean() < 0.02
    odd = batch.at_size(20)  # non-integer factor
    assert odd.images.shape == (3, 3, 20, 20) and odd.crops[0].size == 20

    sub = batch.select([2, 0])
    assert sub.ids == ["i3", "i0"] and torch.equal(sub.masks[1], batch.masks[0]) and sub.crops[0] == batch.crops[2]
    assert batch.select(torch.tensor([True, False, True])).ids == ["i0", "i3"]
    assert batch.select(slice(1, None)).ids == ["i1", "i3"]
    assert batch.select([]).at_size(8).images.shape == (0, 3, 8, 8)
    assert batch.to("cpu").images.device.type == "cpu"
    if torch.cuda.is_available():
        assert batch.to("cuda").dts.device.type == "cuda"


def test_prepare_nothing_usable(tmp_path):
    _make_collection(tmp_path, n=1, bad_mask="i0")
    col = load_collection(tmp_path, full_check=False)
    with pytest.raises(CollectionError, match="none of 1 instances.*i0.png"):
        prepare(col, col.ids, size=16, progress=False)


def test_strong_downscale_is_area_average():
    # a 1024-px checkerboard of 1-px squares shrunk to 32 px: plain bilinear sampling aliases to 0/1 values,
    # the supersampled warp averages to 0.5
    big = (np.indices((1024, 1024)).sum(0) % 2).astype(np.float32)
    crop = CropTransform(0.0, 0.0, 1024.0, 32)
    out = crop_image(big, crop, fill=0.0)
    np.testing.assert_allclose(out, 0.5, atol=0.02)
