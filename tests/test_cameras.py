"""Camera conventions: rotations, projection, reflection camera, crops, multiplex grid."""
import math

import numpy as np
import pytest
import torch

from deformable.cameras import (CropTransform, NDCCameras, PixelCamera, azelcr_from_quat, base_quaternion,
                                matrix_to_quat, multiplex_grid, quat_conjugate, quat_from_azelcr, quat_mul,
                                quat_to_matrix, random_rotation_quats, rotation_error_deg, viewpoint_azel)


def test_quaternion_matrix_round_trip_and_rotation_action():
    q = random_rotation_quats(200, torch.Generator().manual_seed(0), dtype=torch.float64)
    R = quat_to_matrix(q)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(200, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(matrix_to_quat(R), q, atol=1e-10)
    # R X equals q (0, X) q*
    X = torch.randn(200, 3, dtype=torch.float64)
    qx = torch.cat((torch.zeros(200, 1, dtype=torch.float64), X), -1)
    rotated = quat_mul(quat_mul(q, qx), quat_conjugate(q))[:, 1:]
    assert torch.allclose(rotated, torch.einsum("nij,nj->ni", R, X), atol=1e-12)


def test_azelcr_round_trip():
    g = torch.Generator().manual_seed(1)
    az = (torch.rand(100, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    el = (torch.rand(100, generator=g, dtype=torch.float64) * 2 - 1) * 1.4
    cr = (torch.rand(100, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    back = azelcr_from_quat(quat_from_azelcr(az, el, cr))
    assert torch.allclose(back, torch.stack((az, el, cr), -1), atol=1e-9)


def test_base_view_maps_axes_as_documented():
    R = quat_to_matrix(base_quaternion(torch.float64))
    up, tail, left = R @ torch.tensor([0, 0, 1.0], dtype=torch.float64), R @ torch.tensor([0, 1.0, 0], dtype=torch.float64), \
        R @ torch.tensor([1.0, 0, 0], dtype=torch.float64)
    assert torch.allclose(up, torch.tensor([0, -1.0, 0], dtype=torch.float64), atol=1e-12)   # object up -> image up
    assert torch.allclose(tail, torch.tensor([0, 0, 1.0], dtype=torch.float64), atol=1e-12)  # tail away from viewer
    assert torch.allclose(left, torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=1e-12)


def test_multiplex_grid_viewing_sphere_coordinates():
    q = multiplex_grid(8, 5, dtype=torch.float64)
    assert q.shape == (40, 4)
    azel = viewpoint_azel(q)
    az_k = torch.arange(8, dtype=torch.float64).repeat_interleave(5) * 45.0
    el_k = torch.tensor([-60, -30, 0, 30, 60.0], dtype=torch.float64).repeat(8)
    expected_az = torch.remainder(-az_k + 180, 360) - 180
    daz = torch.remainder(azel[:, 0] - expected_az + 180, 360) - 180
    assert daz.abs().max() < 1e-6
    assert torch.allclose(azel[:, 1], el_k, atol=1e-6)
    # positive elevation: the camera is above the object (its direction has +Z in the object frame)
    R = quat_to_matrix(q)
    cam_dir = torch.einsum("kji,j->ki", R, torch.tensor([0, 0, -1.0], dtype=torch.float64))
    assert torch.all(torch.sign(cam_dir[el_k > 0, 2]) > 0)
    car = multiplex_grid(8, 1, elevation=20.0, dtype=torch.float64)
    assert torch.allclose(viewpoint_azel(car)[:, 1], torch.full((8,), 20.0, dtype=torch.float64), atol=1e-6)


def test_rotation_error_known_angles_and_double_cover():
    q = random_rotation_quats(10, torch.Generator().manual_seed(2), dtype=torch.float64)
    assert rotation_error_deg(q, -q).max() < 1e-5
    r30 = quat_from_azelcr(torch.tensor(math.radians(30.0), dtype=torch.float64), 0.0, 0.0)
    assert torch.allclose(rotation_error_deg(quat_mul(r30, q), q), torch.full((10,), 30.0, dtype=torch.float64), atol=1e-6)


def test_flip_camera_mirrors_the_image_of_the_mirrored_object():
    g = torch.Generator().manual_seed(3)
    X = torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    q = random_rotation_quats(1, g, dtype=torch.float64)
    s, t = torch.tensor([0.7], dtype=torch.float64), torch.tensor([[0.1, -0.2]], dtype=torch.float64)
    M = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    a = NDCCameras(s, t, q).project(X)
    b = NDCCameras(s, t, q).flipped().project(X * M)
    assert torch.allclose(b[..., 0], -a[..., 0], atol=1e-12)   # image mirrored left-right
    assert torch.allclose(b[..., 1:], a[..., 1:], atol=1e-12)   # rows and depth unchanged
    cam = PixelCamera(quat_to_matrix(q[0]).numpy(), 3.0, np.array([40.0, 30.0]))
    pa, pb = cam.project(X[0].numpy()), cam.flipped(100.0).project((X[0] * M).numpy())
    assert np.allclose(pb[:, 0], 100.0 - pa[:, 0]) and np.allclose(pb[:, 1:], pa[:, 1:])


def test_ndc_cameras_project_like_the_pixel_camera_and_index_as_a_batch():
    g = torch.Generator().manual_seed(6)
    q = random_rotation_quats(6, g, dtype=torch.float64).view(2, 3, 4)
    s = torch.rand(2, 3, generator=g, dtype=torch.float64) + 0.5
    t = torch.randn(2, 3, 2, generator=g, dtype=torch.float64)
    cams = NDCCameras(s, t, q)
    assert cams.shape == (2, 3) and len(cams) == 2
    X = torch.randn(4, 3, generator=g, dtype=torch.float64)
    flat = cams.reshape(-1)
    proj = flat.project(X)                                                  # (6, 4, 3), one shape for all
    for k in range(6):
        pix = PixelCamera(quat_to_matrix(flat.q[k]).numpy(), float(flat.s[k]), flat.t[k].numpy())
        np.testing.assert_allclose(proj[k].numpy(), pix.project(X.numpy()), atol=1e-12)
    one = cams[1, 2]
    assert one.shape == () and float(one.s) == float(s[1, 2])
    both = NDCCameras.cat([cams[:, :1], cams[:, 1:]], dim=1)
    assert torch.equal(both.q, q) and torch.equal(both.t, t)
    assert torch.equal(cams.flipped().flipped().q, q)                       # the reflection is an involution
    with pytest.raises(ValueError, match="batch shape"):
        NDCCameras(s, t[:1], q)


def test_depth_reversed_twin_is_d_r_m_an_involution_with_the_mirrored_shapes_image():
    g = torch.Generator().manual_seed(7)
    q = random_rotation_quats(8, g, dtype=torch.float64)
    cams = NDCCameras(torch.rand(8, generator=g, dtype=torch.float64) + 0.5,
                      torch.randn(8, 2, generator=g, dtype=torch.float64), q)
    twin = cams.depth_reversed()
    D, M = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)), torch.diag(
        torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(twin.rotations(), D @ cams.rotations() @ M, atol=1e-12, rtol=0)
    assert float(rotation_error_deg(twin.depth_reversed().q, q).max()) < 1e-5
    assert float(rotation_error_deg(twin.q, q).min()) > 1.0                  # another rotation ...
    X = torch.randn(8, 50, 3, generator=g, dtype=torch.float64)
    a, b = cams.project(X), twin.project(X * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(b[..., :2], a[..., :2], atol=1e-12, rtol=0)   # ... with the mirrored shape's image
    torch.testing.assert_close(b[..., 2], -a[..., 2], atol=1e-12, rtol=0)    # and the depth order reversed
    for k in range(8):
        pix = PixelCamera(quat_to_matrix(q[k]).numpy(), 2.0, np.array([5.0, 6.0])).depth_reversed()
        np.testing.assert_allclose(pix.R, twin.rotations()[k].numpy(), atol=1e-12)


def test_crop_camera_conversion_is_exact():
    g = torch.Generator().manual_seed(4)
    q = random_rotation_quats(1, g, dtype=torch.float64)[0]
    cam = PixelCamera(quat_to_matrix(q).numpy(), 55.0, np.array([140.0, 95.0]))
    crop = CropTransform(x0=70.0, y0=20.0, side=150.0, size=64)
    X = np.random.default_rng(0).normal(size=(20, 3))
    pix = cam.project(X)[:, :2]
    s, t, qq = crop.camera_to_ndc(cam)
    ndc = NDCCameras(torch.tensor([s]), torch.as_tensor(t)[None], torch.as_tensor(qq)[None]).project(torch.as_tensor(X)[None])
    ndc = ndc[0]
    crop_px = (ndc[:, :2].numpy() + 1.0) * crop.size / 2.0
    assert np.allclose(crop_px, crop.to_crop(pix), atol=1e-9)
    back = crop.camera_from_ndc(s, t, qq)
    assert np.allclose(back.project(X), cam.project(X), atol=1e-9)
    assert np.allclose(crop.to_original(crop.to_crop(pix)), pix)


def test_pixel_camera_json_rejects_nan():
    cam = PixelCamera(np.eye(3), 2.0, np.array([1.0, 2.0]))
    assert np.allclose(PixelCamera.from_json(cam.to_json()).R, np.eye(3))
    bad = cam.to_json()
    bad["s"] = float("nan")
    with pytest.raises(ValueError):
        PixelCamera.from_json(bad)


def test_perspective_cameras_project_as_a_pinhole_camera_looking_at_the_object():
    """A pinhole camera of focal length f with the object's origin on its optical axis at depth d is the pixel
    camera (R, s = f / d, t = the principal point, focal f), and through a crop the NDC camera with inv_focal."""
    g = torch.Generator().manual_seed(11)
    R = quat_to_matrix(random_rotation_quats(1, g, dtype=torch.float64)[0]).numpy()
    f, d, c = 420.0, 2.3, np.array([310.0, 240.0])
    X = np.random.default_rng(1).normal(scale=0.5, size=(40, 3))
    Xc = X @ R.T + (0.0, 0.0, d)
    pinhole = c + f * Xc[:, :2] / Xc[:, 2:]
    cam = PixelCamera(R, f / d, c, focal=f)
    np.testing.assert_allclose(cam.project(X)[:, :2], pinhole, atol=1e-9)
    assert np.abs(PixelCamera(R, f / d, c).project(X)[:, :2] - pinhole).max() > 5.0   # weak perspective is not it
    crop = CropTransform(x0=150.0, y0=60.0, side=330.0, size=96)
    s, t, q = crop.camera_to_ndc(cam)
    ndc = NDCCameras(torch.tensor([s]), torch.as_tensor(t)[None], torch.as_tensor(q)[None],
                     torch.tensor([crop.inv_focal_ndc(f)], dtype=torch.float64)).project(torch.as_tensor(X)[None])[0]
    np.testing.assert_allclose((ndc[:, :2].numpy() + 1.0) * crop.size / 2.0, crop.to_crop(pinhole), atol=1e-9)
    back = crop.camera_from_ndc(s, t, q, focal=f)
    assert back.focal == f
    np.testing.assert_allclose(back.project(X), cam.project(X), atol=1e-9)
    # the object's inverse distance s * inv_focal is the same in any crop at any resolution
    other = CropTransform(x0=0.0, y0=0.0, side=640.0, size=32)
    assert math.isclose(other.camera_to_ndc(cam)[0] * other.inv_focal_ndc(f), s * crop.inv_focal_ndc(f))
    assert crop.inv_focal_ndc(None) == 0.0
    zero = NDCCameras(torch.tensor([s]), torch.as_tensor(t)[None], torch.as_tensor(q)[None], torch.zeros(1,
                      dtype=torch.float64))
    weak = NDCCameras(torch.tensor([s]), torch.as_tensor(t)[None], torch.as_tensor(q)[None])
    assert torch.equal(zero.project(torch.as_tensor(X)[None]), weak.project(torch.as_tensor(X)[None]))


def test_perspective_cameras_keep_their_focal_length_through_batch_operations_and_mirror_exactly():
    from fitter.multiplex import offset_cameras, zero_offsets

    g = torch.Generator().manual_seed(12)
    q = random_rotation_quats(6, g, dtype=torch.float64).view(2, 3, 4)
    s = torch.rand(2, 3, generator=g, dtype=torch.float64) + 0.5
    t = torch.randn(2, 3, 2, generator=g, dtype=torch.float64) * 0.1
    f = torch.rand(2, 3, generator=g, dtype=torch.float64) * 0.4
    cams = NDCCameras(s, t, q, f)
    assert torch.equal(cams[1, 2].inv_focal, f[1, 2]) and torch.equal(cams.reshape(-1).inv_focal, f.reshape(-1))
    assert torch.equal(NDCCameras.cat([cams[:, :1], cams[:, 1:]], dim=1).inv_focal, f)
    assert cams.detach().inv_focal is not None and cams.to(torch.float32).inv_focal.dtype == torch.float32
    moved = offset_cameras(cams, *zero_offsets(2, 3, torch.float64, "cpu"))
    assert torch.equal(moved.inv_focal, f)
    assert torch.equal(cams.depth_reversed().inv_focal, f)
    with pytest.raises(ValueError, match="mixed"):
        NDCCameras.cat([cams[:, :1], NDCCameras(s[:, 1:], t[:, 1:], q[:, 1:])], dim=1)
    with pytest.raises(ValueError, match="inv_focal"):
        NDCCameras(s, t, q, f[:1])
    # the reflection is exact in perspective: the depths, which set the magnification, are the same
    flat = cams.reshape(-1)
    X = torch.randn(6, 30, 3, generator=g, dtype=torch.float64) * 0.5
    M = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    a, b = flat.project(X), flat.flipped().project(X * M)
    torch.testing.assert_close(b[..., 0], -a[..., 0], atol=1e-12, rtol=0)
    torch.testing.assert_close(b[..., 1:], a[..., 1:], atol=1e-12, rtol=0)
    cam = PixelCamera(quat_to_matrix(q[0, 0]).numpy(), 80.0, np.array([40.0, 30.0]), focal=150.0)
    pa, pb = cam.project(X[0].numpy()), cam.flipped(100.0).project((X[0] * M).numpy())
    assert np.allclose(pb[:, 0], 100.0 - pa[:, 0]) and np.allclose(pb[:, 1:], pa[:, 1:])


def test_perspective_projection_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(13)
    X = torch.randn(1, 12, 3, generator=g, dtype=torch.float64) * 0.5
    q0 = random_rotation_quats(1, g, dtype=torch.float64)
    t0 = torch.tensor([[0.05, -0.1]], dtype=torch.float64)

    def project(s, t, q, f):
        return NDCCameras(s, t, q, f).project(X)

    args = (torch.tensor([0.7], dtype=torch.float64, requires_grad=True), t0.clone().requires_grad_(True),
            q0.clone().requires_grad_(True), torch.tensor([0.6], dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(project, args, eps=1e-6, atol=1e-7)


def test_pixel_camera_json_carries_a_focal_length_and_rejects_a_bad_one():
    cam = PixelCamera(np.eye(3), 2.0, np.array([1.0, 2.0]), focal=500.0)
    assert PixelCamera.from_json(cam.to_json()).focal == 500.0
    assert "focal" not in PixelCamera(np.eye(3), 2.0, np.array([1.0, 2.0])).to_json()   # weak: the old schema
    for bad in (0.0, -3.0, float("inf")):
        with pytest.raises(ValueError, match="focal"):
            PixelCamera.from_json(dict(cam.to_json(), focal=bad))
