"""Lambertian shading (deformable.shading): against a per-camera reference, an analytic sphere, the reflection
renders and the depth-reversed twin it is there to tell apart."""
import math

import torch

from deformable.cameras import NDCCameras, quat_normalize
from deformable.rasterizer import RenderSettings
from deformable.shading import Lighting, lambertian_shading, light_directions, texel_normals
from deformable.template import icosphere
from deformable.texels import texel_barycentrics
from fitter.multiplex import Multiplex, render_hypotheses


def _sphere(level: int = 3, dtype=torch.float64):
    V, F = icosphere(level)
    return torch.as_tensor(V, dtype=dtype)[None], torch.as_tensor(F, dtype=torch.long)


def _reference_shading(normals, rotations, light):
    """Per camera and texel: turn the camera-frame normal towards the viewer (-z), dot it with the light."""
    ambient, d = light_directions(light)
    n_cam = torch.einsum("bkij,bftj->bkfti", rotations, normals)
    n_v = n_cam * -torch.sign(n_cam[..., 2:3])
    lam = torch.relu((n_v * d[:, :, None, None, :]).sum(-1))
    a = ambient[:, :, None, None]
    return a + (1 - a) * lam


def _random_rotations(*shape, generator):
    q = quat_normalize(torch.randn(*shape, 4, generator=generator, dtype=torch.float64))
    return NDCCameras(torch.ones(shape, dtype=torch.float64), torch.zeros(*shape, 2, dtype=torch.float64),
                      q).rotations()


def test_texel_normals_of_a_sphere_are_its_radii():
    V, F = _sphere()
    n = texel_normals(V, F, 3)
    assert n.shape == (1, len(F), 9, 3)
    assert torch.allclose(n.norm(dim=-1), torch.ones((), dtype=n.dtype), atol=1e-12)
    # the interpolated vertex normals of a unit icosphere point along the texel's radius (to about a degree)
    pts = torch.einsum("tk,fkc->ftc", texel_barycentrics(3, dtype=V.dtype), V[0][F])
    assert (n[0] - torch.nn.functional.normalize(pts, dim=-1)).norm(dim=-1).max() < 0.02


def test_shading_matches_the_per_camera_reference_and_weights_only_the_normals_gradient():
    g = torch.Generator().manual_seed(0)
    V, F = _sphere(2)
    V = V * torch.tensor([1.0, 0.6, 1.3], dtype=V.dtype)          # an ellipsoid: normals are not radii
    n = texel_normals(V.expand(2, -1, -1), F, 3).detach().requires_grad_(True)
    R = _random_rotations(2, 3, generator=g)
    light = torch.randn(2, 3, 3, generator=g, dtype=torch.float64).requires_grad_(True)
    w = torch.softmax(torch.randn(2, 3, generator=g, dtype=torch.float64), -1)
    fast = lambertian_shading(n, R, light, normal_weights=w)
    ref = _reference_shading(n, R, light)
    assert torch.allclose(fast, ref, atol=1e-12)
    c = torch.randn(2, 3, generator=g, dtype=torch.float64)
    gn, gl = torch.autograd.grad((fast.sum((2, 3)) * c).sum(), (n, light))
    gn_ref, gl_ref = torch.autograd.grad((ref.sum((2, 3)) * c * w).sum(), (n, light), retain_graph=True)
    assert torch.allclose(gn, gn_ref, atol=1e-10)                  # the normals' gradient: weighted by w_k
    gl_unweighted, = torch.autograd.grad((ref.sum((2, 3)) * c).sum(), light)
    assert torch.allclose(gl, gl_unweighted, atol=1e-10)           # each light's own gradient: unweighted
    assert gl.abs().sum() > 0


def _render(V, F, q, light, flip=False, size=64, s=0.8):
    cams = NDCCameras(torch.full((1, 1), s, dtype=V.dtype), torch.zeros(1, 1, 2, dtype=V.dtype), q.view(1, 1, 4))
    tex = torch.ones(1, len(F), 9, 3, dtype=V.dtype)
    settings = RenderSettings(size, 1e-5, 1e-2, False)
    return render_hypotheses(V, F, cams, settings, tex, flip=flip, lighting=Lighting(light.view(1, 1, 3)))


def test_a_frontally_lit_sphere_is_ambient_plus_cosine():
    V, F = _sphere()
    alpha, rgb = _render(V, F, torch.tensor([1.0, 0, 0, 0], dtype=V.dtype), torch.zeros(3, dtype=V.dtype))
    S, s = 64, 0.8
    c = (torch.arange(S, dtype=V.dtype) + 0.5) / S * 2 - 1
    r = torch.sqrt(c[None, :] ** 2 + c[:, None] ** 2) / s
    inside = r < 0.85
    expect = 0.5 + 0.5 * torch.sqrt((1 - r ** 2).clamp_min(0))
    err = (rgb[0, 0, ..., 0] - expect)[inside].abs()
    assert err.max() < 0.03, float(err.max())
    assert float(rgb[0, 0, ..., 0][inside].min()) < 0.8          # the shading is there, darker towards the rim


def test_the_reflection_render_is_the_mirrored_image_with_the_light_mirrored():
    V, F = _sphere()
    V = V * torch.tensor([1.0, 1.4, 0.7], dtype=V.dtype)          # mirror-symmetric in x, as the fitter's shapes
    q = quat_normalize(torch.tensor([0.9, 0.3, -0.2, 0.25], dtype=V.dtype))
    light = torch.tensor([0.2, 0.8, -0.5], dtype=V.dtype)
    _, rgb = _render(V, F, q, light)
    _, rgb_f = _render(V, F, q, light, flip=True)
    assert (rgb_f - rgb.flip(-2)).abs().mean() < 0.01
    assert (rgb.flip(-2) - rgb).abs().mean() > 0.02              # the light is off-axis: mirroring matters


def test_depth_reversed_twins_share_the_silhouette_but_not_the_shading():
    V, F = _sphere()
    # a dome: flat on top, round below; mirror-symmetric in x like every fitted shape
    V = V.clone()
    V[..., 2] = torch.where(V[..., 2] > 0, 0.3 * V[..., 2], V[..., 2])
    q = quat_normalize(torch.tensor([0.85, 0.45, 0.2, 0.1], dtype=V.dtype))
    cam = NDCCameras(torch.ones(1, dtype=V.dtype), torch.zeros(1, 2, dtype=V.dtype), q[None])
    twin = cam.depth_reversed().q[0]
    light = torch.tensor([0.0, 0.3, -0.8], dtype=V.dtype)
    a1, rgb1 = _render(V, F, q, light)
    a2, rgb2 = _render(V, F, twin, light)
    assert (a1 - a2).abs().max() < 1e-3
    inside = (a1[0, 0] > 0.99) & (a2[0, 0] > 0.99)
    assert (rgb1 - rgb2)[0, 0][inside].abs().mean() > 0.05


def test_multiplex_lights_default_to_a_frontal_light_and_follow_pruning():
    q = quat_normalize(torch.randn(2, 5, 4, generator=torch.Generator().manual_seed(1)))
    mp = Multiplex.from_cameras(NDCCameras(torch.ones(2, 5), torch.zeros(2, 5, 2), q))
    assert mp.light.shape == (2, 5, 3) and mp.light.abs().sum() == 0
    mp.light = torch.arange(30, dtype=torch.float32).view(2, 5, 3)
    mp.weights = torch.tensor([[0.1, 0.5, 0.1, 0.2, 0.1], [0.6, 0.1, 0.1, 0.1, 0.1]])
    kept = mp.prune(2)
    assert torch.equal(kept.light[0], mp.light[0, [1, 3]])
    assert torch.equal(kept.light[1, 0], mp.light[1, 0])
    assert math.isclose(float(light_directions(torch.zeros(3))[0]), 0.5)


def test_the_twin_cannot_reproduce_the_photo_shading_even_with_its_own_best_light():
    """The mechanism FitConfig.shading relies on: fit each hypothesis's light to a shaded photo of a dome; the
    true camera explains it, its depth-reversed twin (same silhouette) does not; unshaded, the two tie."""
    from fitter.losses import pixel_l1_loss
    V, F = _sphere()
    V = V.clone().float()
    V[..., 2] = torch.where(V[..., 2] > 0, 0.3 * V[..., 2], V[..., 2])
    q = quat_normalize(torch.tensor([0.85, 0.45, 0.2, 0.1]))
    twin = NDCCameras(torch.ones(1), torch.zeros(1, 2), q[None]).depth_reversed().q[0]
    cams = NDCCameras(torch.full((1, 2), 0.8), torch.zeros(1, 2, 2), torch.stack((q, twin))[None])
    tex = torch.full((1, len(F), 9, 3), 0.8)
    settings = RenderSettings(48, 1e-5, 1e-2, False)
    true_light = torch.tensor([[[-0.5, 0.4, -0.6]]])
    photo_alpha, photo = render_hypotheses(V, F, cams[:, :1], settings, tex, lighting=Lighting(true_light))
    mask = photo_alpha[:, 0].detach()
    target = photo[:, 0].detach()[:, None]
    light = torch.zeros(1, 2, 3, requires_grad=True)
    opt = torch.optim.Adam([light], lr=0.05)
    for _ in range(150):
        opt.zero_grad()
        _, rgb = render_hypotheses(V, F, cams, settings, tex, lighting=Lighting(light))
        pixel_l1_loss(rgb, target, mask[:, None]).sum().backward()
        opt.step()
    with torch.no_grad():
        _, rgb = render_hypotheses(V, F, cams, settings, tex, lighting=Lighting(light))
        shaded = pixel_l1_loss(rgb, target, mask[:, None])[0]
        _, flat = render_hypotheses(V, F, cams, settings, tex)
        unshaded = pixel_l1_loss(flat, target, mask[:, None])[0]
    assert float(shaded[0]) < 0.25 * float(shaded[1]), shaded
    assert abs(float(unshaded[0] - unshaded[1])) < 0.1 * float(unshaded[0]), unshaded
