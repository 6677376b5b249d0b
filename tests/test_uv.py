import math

import pytest
import torch

from deformable.symmetry import find_symmetry, mirror_points
from deformable.template import icosphere
from deformable.texels import texel_barycentrics
from deformable.uv import (
    face_texel_uv,
    sample_face_textures,
    sample_uv_image,
    sphere_to_uv,
    uv_grid_sphere_points,
    uv_image_size,
    uv_to_sphere,
)


def _rand_sphere(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=dtype)
    return p / p.norm(dim=-1, keepdim=True)


def test_uv_image_size_matches_spec():
    assert uv_image_size(1280) == (128, 256)
    assert uv_image_size(456) == (128, 256) and uv_image_size(1820) == (128, 256)
    assert uv_image_size(455) == (64, 128) and uv_image_size(1821) == (256, 512)
    assert uv_image_size(1280, T=3) == (64, 128)
    with pytest.raises(ValueError):
        uv_image_size(0)


def test_uv_conventions_pole_seam_and_head():
    pts = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [0, -1.0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]],
                       dtype=torch.float64)
    uv = sphere_to_uv(pts)
    assert uv[0, 1] == -1 and uv[1, 1] == 1  # +Z is the top row
    assert torch.allclose(uv[2], torch.tensor([0.0, 0.0], dtype=torch.float64))  # -Y (bird's head) at the centre
    assert torch.allclose(uv[3, 0], torch.tensor(0.5, dtype=torch.float64))  # +X (left) at u = +0.5
    assert torch.allclose(uv[4, 0], torch.tensor(-0.5, dtype=torch.float64))
    assert uv[5, 0] == -1.0  # +Y (tail) is the seam, wrapped into [-1, 1)
    assert torch.all(uv[:, 0] >= -1) and torch.all(uv[:, 0] < 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sphere_uv_round_trip(dtype):
    p = _rand_sphere(2000, dtype=dtype)
    uv = sphere_to_uv(p)
    assert uv.dtype == dtype and uv.shape == (2000, 2)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(uv_to_sphere(uv), p, atol=tol)
    q = uv_to_sphere(uv)
    assert torch.allclose(q.norm(dim=-1), torch.ones(2000, dtype=dtype), atol=tol)
    # and the other way, away from the poles where u is undefined
    g = torch.Generator().manual_seed(3)
    uv2 = torch.rand(1000, 2, generator=g, dtype=dtype) * 2 - 1
    uv2[:, 1] = uv2[:, 1] * 0.98
    assert torch.allclose(sphere_to_uv(uv_to_sphere(uv2)), uv2, atol=1e-4 if dtype == torch.float32 else 1e-10)
    # chord points (not unit) map like their directions
    assert torch.allclose(sphere_to_uv(3.7 * p), uv, atol=tol)


def test_mirror_is_u_negation():
    p = _rand_sphere(3000, seed=1)
    uv, uvm = sphere_to_uv(p), sphere_to_uv(mirror_points(p, 0))
    du = torch.remainder(uvm[:, 0] + uv[:, 0] + 1.0, 2.0) - 1.0  # u_m = -u modulo the period 2
    assert du.abs().max() < 1e-12
    assert torch.equal(uvm[:, 1], uv[:, 1])
    # the y-mirror is not u-negation (the test can fail)
    uvy = sphere_to_uv(mirror_points(p, 1))
    assert (torch.remainder(uvy[:, 0] + uv[:, 0] + 1.0, 2.0) - 1.0).abs().max() > 0.5


def test_grid_points_sample_back_the_image_exactly():
    H, W = 16, 32
    pts = uv_grid_sphere_points(H, W, dtype=torch.float64)
    assert pts.shape == (H, W, 3)
    uv = sphere_to_uv(pts)
    u = (2 * torch.arange(W, dtype=torch.float64) + 1) / W - 1
    v = (2 * torch.arange(H, dtype=torch.float64) + 1) / H - 1
    assert torch.allclose(uv[..., 0], u.expand(H, W), atol=1e-12)
    assert torch.allclose(uv[..., 1], v[:, None].expand(H, W), atol=1e-12)
    img = torch.rand(2, 3, H, W, dtype=torch.float64)
    out = sample_uv_image(img, uv)  # (2, 3, H, W)
    assert torch.allclose(out, img, atol=1e-10)


def _paint(H, W, fn):
    """A UV image painted with fn(sphere point) at pixel centres: (1, 3, H, W)."""
    return fn(uv_grid_sphere_points(H, W, dtype=torch.float64)).permute(2, 0, 1)[None]


def _smooth(p):
    x, y, z = p.unbind(-1)
    return torch.stack((x + 0.5 * y * y, torch.sin(2 * y) * z, 0.3 * x * y - z), dim=-1)


def test_painted_function_is_recovered_and_seam_is_continuous():
    img = _paint(128, 256, _smooth)
    p = _rand_sphere(4000, seed=2)
    p = p[p[:, 2].abs() < 0.97]  # the top and bottom half-rows are clamped: stay off the poles
    got = sample_uv_image(img, sphere_to_uv(p)[None])[0, :, 0].T
    assert (got - _smooth(p)).abs().max() < 2e-3
    # straddling the seam (+Y): u just below 1 and just above -1 give neighbouring values
    eps = 1e-4
    uv = torch.tensor([[[1 - eps, 0.1], [-1 + eps, 0.1], [1.0, 0.1], [-1.0, 0.1]]], dtype=torch.float64)
    s = sample_uv_image(img, uv)[0, :, 0]  # (3, 4)
    assert (s[:, 0] - s[:, 1]).abs().max() < 1e-3
    assert torch.allclose(s[:, 2], s[:, 3], atol=1e-12)
    # at the seam itself the value is the average of the first and last columns
    W = img.shape[-1]
    cols = sample_uv_image(img, torch.tensor([[[1 / W - 1, 0.1], [1 - 1 / W, 0.1]]], dtype=torch.float64))[0, :, 0]
    assert torch.allclose(s[:, 3], cols.mean(1), atol=1e-12)


def test_face_texel_uv_layout_and_painting():
    S, F = icosphere(2)
    Sg, Fg = torch.from_numpy(S), torch.from_numpy(F)
    tuv = face_texel_uv(Sg, Fg, T=6)
    assert tuv.shape == (F.shape[0], 36, 2) and tuv.dtype == torch.float64
    bary = texel_barycentrics(6)
    k = 17
    pt = (bary[k, :, None] * Sg[Fg[5]]).sum(0)
    assert torch.allclose(tuv[5, k], sphere_to_uv(pt[None])[0], atol=1e-14)
    img = _paint(128, 256, _smooth)
    tex = sample_face_textures(img.expand(2, -1, -1, -1), tuv)
    assert tex.shape == (2, F.shape[0], 36, 3)
    ref = _smooth(torch.einsum("tk,fkc->ftc", bary, Sg[Fg]) / torch.einsum("tk,fkc->ftc", bary, Sg[Fg]).norm(
        dim=-1, keepdim=True))
    polar = uv_to_sphere(tuv)[..., 2].abs() > 0.97
    assert (tex[0] - ref)[~polar].abs().max() < 3e-3
    assert torch.equal(tex[0], tex[1])


def test_flipped_uv_image_textures_the_mirrored_faces():
    S, F = icosphere(2)
    sym = find_symmetry(S, tol=1e-12)
    m = sym.mirror_vertex_map()
    Sg = torch.from_numpy(S)
    img = torch.rand(2, 3, 64, 128, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    tex = sample_face_textures(img, face_texel_uv(Sg, torch.from_numpy(F)))
    tex_m = sample_face_textures(img.flip(-1), face_texel_uv(Sg, torch.from_numpy(m[F])))
    assert torch.allclose(tex, tex_m, atol=1e-9)
    # the unflipped image does not texture the mirrored faces the same way (the test can fail)
    tex_wrong = sample_face_textures(img, face_texel_uv(Sg, torch.from_numpy(m[F])))
    assert (tex - tex_wrong).abs().max() > 0.3
    # the mirror faces are faces of the mesh (reversed orientation): the mirror symmetry of the textured mesh
    faces_set = {tuple(sorted(f)) for f in F.tolist()}
    assert all(tuple(sorted(f)) in faces_set for f in m[F].tolist())


def test_sampler_gradients_and_float32():
    S, F = icosphere(1)
    tuv = face_texel_uv(torch.from_numpy(S), torch.from_numpy(F), T=2)
    img = torch.rand(1, 2, 4, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: sample_face_textures(x, tuv), (img,))
    out32 = sample_face_textures(img.detach().float(), tuv.float())
    assert out32.dtype == torch.float32
    assert torch.allclose(out32.double(), sample_face_textures(img.detach(), tuv), atol=1e-5)
    # per-instance grids are accepted too
    assert torch.allclose(sample_face_textures(img.detach(), tuv[None]), sample_face_textures(img.detach(), tuv))


def test_uv_functions_follow_tensor_device_and_shape():
    p = _rand_sphere(24).reshape(2, 3, 4, 3)
    assert sphere_to_uv(p).shape == (2, 3, 4, 2)
    assert uv_to_sphere(sphere_to_uv(p)).shape == (2, 3, 4, 3)
    assert math.isclose(float(uv_grid_sphere_points(4, 8).norm(dim=-1).max()), 1.0, rel_tol=1e-6)
