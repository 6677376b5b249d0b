"""Tests of deformable.rasterizer: gradients, analytic areas, the dense reference, colour, flip camera, batching."""
from __future__ import annotations

import math

import pytest
import torch
import trimesh

from deformable.cameras import NDCCameras, quat_from_azelcr
from deformable.rasterizer import soft_rasterize, soft_rasterize_reference
from deformable.texels import texel_barycentrics, texel_index
from deformable import rasterizer as rz

F64 = torch.float64


def _random_mesh(B=2, V=10, F=12, seed=0, dtype=F64, spread=0.7):
    g = torch.Generator().manual_seed(seed)
    verts = (torch.rand(B, V, 3, generator=g, dtype=dtype) * 2 - 1) * spread
    faces = torch.stack([torch.randperm(V, generator=g)[:3] for _ in range(F)])
    return verts, faces, g


def _sphere(B=1, subdivisions=1, scale=0.6, seed=0, dtype=F64):
    """A bumpy (asymmetric) sphere under B views, projected to NDC with deformable.cameras.project."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    X = torch.tensor(m.vertices, dtype=dtype)
    X = X * (1 + 0.2 * torch.sin(3 * X[:, :1] + 1) * torch.cos(2 * X[:, 1:2]))
    faces = torch.tensor(m.faces, dtype=torch.long)
    g = torch.Generator().manual_seed(seed)
    az, el, cr = (torch.rand(3, B, generator=g, dtype=dtype) - 0.5) * torch.tensor([[6.0], [2.0], [0.6]], dtype=dtype)
    q = quat_from_azelcr(az, el, cr)
    s = torch.full((B,), scale, dtype=dtype)
    t = (torch.rand(B, 2, generator=g, dtype=dtype) - 0.5) * 0.2
    return X, faces, s, t, q


# ----------------------------------------------------------------------------------------------------------------
# Gradients
# ----------------------------------------------------------------------------------------------------------------
def test_gradcheck_silhouette_verts():
    torch.manual_seed(1)
    verts = (torch.rand(1, 5, 3, dtype=F64) * 1.2 - 0.6).requires_grad_()
    faces = torch.tensor([[0, 1, 2], [2, 3, 4], [0, 3, 1]])
    assert torch.autograd.gradcheck(lambda v: soft_rasterize(v, faces, 8, sigma=3e-2).alpha, (verts,),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_textured_verts_and_textures():
    torch.manual_seed(2)
    verts = (torch.rand(2, 5, 3, dtype=F64) * 1.2 - 0.6).requires_grad_()
    faces = torch.tensor([[0, 1, 2], [2, 3, 4], [0, 3, 1]])
    # Per-face constant colours for the vertex check (texel switches are jumps, not slopes) ...
    flat = torch.rand(2, 3, 1, 3, dtype=F64).expand(-1, -1, 4, -1).contiguous()

    def render_v(v):
        out = soft_rasterize(v, faces, 8, sigma=3e-2, gamma=0.3, face_textures=flat)
        return out.alpha, out.rgb

    assert torch.autograd.gradcheck(render_v, (verts,), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)
    # ... and per-texel colours for the texture check.
    tex = torch.rand(2, 3, 4, 3, dtype=F64).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda t: soft_rasterize(verts.detach(), faces, 8, sigma=3e-2, gamma=0.3, face_textures=t).rgb, (tex,),
        eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


# ----------------------------------------------------------------------------------------------------------------
# Against geometry and the dense reference
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_triangle_area_as_sigma_goes_to_zero(dtype):
    S = 64
    tri = torch.tensor([[[-0.71, -0.52, 0.0], [0.63, -0.33, 0.0], [-0.12, 0.77, 0.0]]], dtype=dtype)
    faces = torch.tensor([[0, 1, 2]])
    a, b, c = tri[0, :, :2].double()
    area = 0.5 * abs(float((b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0]))
    perimeter = float((b - a).norm() + (c - b).norm() + (a - c).norm())
    for winding in (faces, faces.flip(1)):  # both sides render
        alpha = soft_rasterize(tri, winding, S, sigma=1e-8).alpha
        covered = float(alpha.double().sum()) * (2.0 / S) ** 2
        assert abs(covered - area) < perimeter * (1.0 / S), (covered, area)
        assert float(alpha.max()) > 0.999 and float(alpha.min()) == 0.0


def test_fast_matches_dense_reference_values_and_gradients():
    verts, faces, g = _random_mesh(B=2, V=10, F=14, seed=3)
    faces[0] = torch.tensor([1, 1, 2])  # a zero-length edge (and zero area)
    tex_b = torch.rand(2, 14, 9, 3, generator=g, dtype=F64)
    tex_1 = torch.rand(1, 14, 9, 3, generator=g, dtype=F64)  # one texture shared by the batch
    wa = torch.randn(2, 20, 20, generator=g, dtype=F64)
    wc = torch.randn(2, 20, 20, 3, generator=g, dtype=F64)
    for tex in (None, tex_b, tex_1):
        results = []
        for fn in (soft_rasterize, soft_rasterize_reference):
            v = verts.clone().requires_grad_()
            t = None if tex is None else tex.clone().requires_grad_()
            out = fn(v, faces, 20, sigma=2e-3, gamma=3e-2, face_textures=t)
            loss = (out.alpha * wa).sum() + (0 if t is None else (out.rgb * wc).sum())
            grads = torch.autograd.grad(loss, (v,) if t is None else (v, t))
            results.append((out, grads))
        (fast, g_fast), (ref, g_ref) = results
        assert fast.pairs == ref.pairs > 0
        assert torch.allclose(fast.alpha, ref.alpha, atol=1e-6, rtol=0)
        if tex is not None:
            assert torch.allclose(fast.rgb, ref.rgb, atol=1e-6, rtol=0)
        for a, b in zip(g_fast, g_ref):
            assert torch.isfinite(a).all()
            assert float((a - b).abs().max()) <= 1e-6 * max(1.0, float(b.abs().max()))


@pytest.mark.parametrize("shared_texture", [False, True])
def test_many_chunks_over_several_workers_match_one_chunk(monkeypatch, shared_texture):
    monkeypatch.setenv("CMFIT_RASTERIZER", "torch")  # chunks and workers are the pure-torch path's
    X, faces, s, t, q = _sphere(B=3, subdivisions=2, seed=12)
    verts = NDCCameras(s, t, q).project(X)
    g = torch.Generator().manual_seed(13)
    tex = torch.rand(1 if shared_texture else 3, faces.shape[0], 9, 3, generator=g, dtype=F64)
    wa = torch.randn(3, 32, 32, generator=g, dtype=F64)
    wc = torch.randn(3, 32, 32, 3, generator=g, dtype=F64)

    def render():
        v, tx = verts.clone().requires_grad_(), tex.clone().requires_grad_()
        out = soft_rasterize(v, faces, 32, sigma=3e-4, face_textures=tx)
        grads = torch.autograd.grad((out.alpha * wa).sum() + (out.rgb * wc).sum(), (v, tx))
        return out, grads

    monkeypatch.setattr(rz, "_WORKERS", 1)
    one, g_one = render()
    monkeypatch.setattr(rz, "_CHUNK_PAIRS", 200)  # dozens of chunks ...
    monkeypatch.setattr(rz, "_WORKERS", 3)  # ... split over three worker threads
    many, g_many = render()
    assert many.pairs == one.pairs
    assert torch.allclose(many.alpha, one.alpha, atol=1e-12)
    assert torch.allclose(many.rgb, one.rgb, atol=1e-12)
    for a, b in zip(g_many, g_one):
        assert torch.allclose(a, b, atol=1e-9)


def test_collinear_face_is_finite_and_matches_reference():
    verts, faces, _ = _random_mesh(B=1, V=10, F=4, seed=11)
    verts[:, 9] = 0.5 * (verts[:, 7] + verts[:, 8])
    faces[1] = torch.tensor([7, 9, 8])  # zero area, no repeated index: never "inside", only its blur
    v = verts.clone().requires_grad_()
    tex = torch.rand(1, 4, 4, 3, dtype=F64)
    fast = soft_rasterize(v, faces, 20, sigma=2e-3, face_textures=tex)
    ref = soft_rasterize_reference(verts, faces, 20, sigma=2e-3, face_textures=tex)
    assert torch.allclose(fast.alpha, ref.alpha, atol=1e-6) and torch.allclose(fast.rgb, ref.rgb, atol=1e-6)
    (g,) = torch.autograd.grad(fast.alpha.sum() + fast.rgb.sum(), v)
    assert torch.isfinite(g).all()
    line_only = soft_rasterize(verts, faces[1:2], 20, sigma=2e-3).alpha
    assert 0.0 < float(line_only.max()) <= 0.5 + 1e-12  # D = 1/2 on the segment, never more


def test_culled_pairs_are_exactly_zero_and_counted():
    tri = torch.tensor([[[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.0, 0.3, 0.0]]], dtype=F64)
    faces = torch.tensor([[0, 1, 2]])
    sigma, eps, S = 1e-3, 1e-4, 64
    out = soft_rasterize(tri, faces, S, sigma=sigma, eps=eps)
    r = rz.cull_radius(sigma, eps)
    c = (2 * torch.arange(S, dtype=F64) + 1 - S) / S
    # Pixels farther than the cull radius from the triangle's bounding box are exactly 0, nearer ones are not.
    far_x = (c < -0.3 - r) | (c > 0.3 + r)
    assert float(out.alpha[0][:, far_x].abs().max()) == 0.0
    assert float(out.alpha[0][S // 2, S // 2]) > 0.99
    assert out.pairs == int((out.alpha > 0).sum())  # one face: one pair per lit pixel


def test_texel_lookup_matches_texels_module_inside_faces():
    g = torch.Generator().manual_seed(4)
    for T in (1, 3, 6):
        w = torch.rand(5000, 3, generator=g, dtype=F64)
        w = w / w.sum(-1, keepdim=True)
        assert torch.equal(rz._texel(w[:, 1], w[:, 2], T).long(), texel_index(w, T))
        # Each texel's own centroid reads that texel.
        cb = texel_barycentrics(T)
        assert torch.equal(rz._texel(cb[:, 1], cb[:, 2], T).long(), torch.arange(T * T))
        # On the edge w0 = 0 (where clipped outside pixels land) the texel read is the adjacent one, not the
        # one that rounding past the diagonal would pick (the transposed cell).
        raw = torch.rand(1000, 1, generator=g, dtype=F64) * torch.tensor([-0.3, 1.0, 1.0], dtype=F64)
        raw[:, 2] = 1 - raw[:, 0] - raw[:, 1]  # a point outside, beyond edge w0 = 0
        w = raw.clamp(0, 1)
        w = w / w.sum(-1, keepdim=True)  # clipped and renormalised as for a pixel outside the face
        idx = rz._texel(w[:, 1], w[:, 2], T).long()
        dist = (cb[idx, 1:] - w[:, 1:]).norm(dim=-1)
        assert float(dist.max()) < 1.0 / T


# ----------------------------------------------------------------------------------------------------------------
# Colour, symmetry, batching, bad input
# ----------------------------------------------------------------------------------------------------------------
def test_uniform_texture_renders_that_colour_inside_and_black_outside():
    X, faces, s, t, q = _sphere(B=2, subdivisions=2)
    verts = NDCCameras(s, t, q).project(X)
    colour = torch.tensor([0.2, 0.55, 0.9], dtype=F64)
    tex = colour.expand(2, faces.shape[0], 36, 3).contiguous()
    out = soft_rasterize(verts, faces, 48, sigma=1e-4, face_textures=tex)
    inside = out.alpha > 0.5
    assert int(inside.sum()) > 500
    assert torch.allclose(out.rgb[inside], colour.expand(int(inside.sum()), 3), atol=1e-6)
    lit = out.alpha > 0
    assert torch.allclose(out.rgb[lit], colour.expand(int(lit.sum()), 3), atol=1e-5)
    assert float(out.rgb[~lit].abs().max()) == 0.0
    assert int((~lit).sum()) > 500


def test_flip_camera_renders_the_mirror_image_of_the_mirrored_mesh():
    X, faces, s, t, q = _sphere(B=3, subdivisions=2, seed=5)
    g = torch.Generator().manual_seed(6)
    tex = torch.rand(3, faces.shape[0], 9, 3, generator=g, dtype=F64)
    S = 40
    a = soft_rasterize(NDCCameras(s, t, q).project(X), faces, S, sigma=3e-4, face_textures=tex)
    Xm = X * torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    b = soft_rasterize(NDCCameras(s, t, q).flipped().project(Xm), faces, S, sigma=3e-4, face_textures=tex)
    assert float(a.alpha.max()) > 0.99
    assert torch.allclose(b.alpha, a.alpha.flip(-1), atol=1e-9)
    assert torch.allclose(b.rgb, a.rgb.flip(-2), atol=1e-9)
    # The mesh is not symmetric, so this is not trivially true of the unflipped image.
    assert float((a.alpha - a.alpha.flip(-1)).abs().max()) > 0.5


def test_batch_equals_separate_calls():
    X, faces, s, t, q = _sphere(B=3, subdivisions=1, seed=7)
    verts = NDCCameras(s, t, q).project(X).requires_grad_()
    g = torch.Generator().manual_seed(8)
    tex = torch.rand(3, faces.shape[0], 4, 3, generator=g, dtype=F64).requires_grad_()
    whole = soft_rasterize(verts, faces, 24, sigma=5e-4, face_textures=tex)
    gv, gt = torch.autograd.grad(whole.alpha.sum() + whole.rgb.square().sum(), (verts, tex))
    pairs = 0
    for b in range(3):
        v1 = verts[b:b + 1].detach().requires_grad_()
        t1 = tex[b:b + 1].detach().requires_grad_()
        one = soft_rasterize(v1, faces, 24, sigma=5e-4, face_textures=t1)
        gv1, gt1 = torch.autograd.grad(one.alpha.sum() + one.rgb.square().sum(), (v1, t1))
        assert torch.allclose(one.alpha[0], whole.alpha[b], atol=1e-12)
        assert torch.allclose(one.rgb[0], whole.rgb[b], atol=1e-12)
        assert torch.allclose(gv1[0], gv[b], atol=1e-10)
        assert torch.allclose(gt1[0], gt[b], atol=1e-10)
        pairs += one.pairs
    assert pairs == whole.pairs


def test_float32_agrees_with_float64():
    X, faces, s, t, q = _sphere(B=2, subdivisions=2, seed=9)
    v64 = NDCCameras(s, t, q).project(X)
    a64 = soft_rasterize(v64, faces, 32).alpha
    a32 = soft_rasterize(v64.float(), faces, 32).alpha
    assert a32.dtype == torch.float32
    assert float((a32.double() - a64).abs().max()) < 1e-3


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_vertices_raise_a_clear_error(bad):
    verts, faces, _ = _random_mesh(B=2)
    verts[1, 3, 0] = bad
    with pytest.raises(ValueError, match="non-finite"):
        soft_rasterize(verts, faces, 16)
    with pytest.raises(ValueError, match="non-finite"):
        soft_rasterize_reference(verts, faces, 16)


def test_bad_shapes_raise_value_errors():
    verts, faces, _ = _random_mesh(B=2, F=12)
    with pytest.raises(ValueError, match="face_textures"):
        soft_rasterize(verts, faces, 16, face_textures=torch.rand(2, 12, 5, 3, dtype=F64))  # 5 is not T*T
    with pytest.raises(ValueError, match="face indices"):
        soft_rasterize(verts, faces + 100, 16)
    with pytest.raises(ValueError, match="verts"):
        soft_rasterize(verts[0], faces, 16)


def test_mesh_outside_the_image_renders_nothing_and_keeps_gradients_finite():
    verts, faces, _ = _random_mesh(B=1)
    verts = (verts + 5.0).requires_grad_()
    out = soft_rasterize(verts, faces, 16, face_textures=torch.rand(1, 12, 4, 3, dtype=F64))
    assert out.pairs == 0 and float(out.alpha.detach().abs().max()) == 0.0
    assert float(out.rgb.detach().abs().max()) == 0.0
    (g,) = torch.autograd.grad(out.alpha.sum() + out.rgb.sum(), verts)
    assert torch.equal(g, torch.zeros_like(g))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    verts, faces, g = _random_mesh(B=2, V=10, F=14, seed=10)
    tex = torch.rand(2, 14, 9, 3, generator=g, dtype=F64)
    cpu = soft_rasterize(verts, faces, 20, sigma=2e-3, face_textures=tex)
    gpu = soft_rasterize(verts.cuda(), faces.cuda(), 20, sigma=2e-3, face_textures=tex.cuda())
    assert torch.allclose(gpu.alpha.cpu(), cpu.alpha, atol=1e-9)
    assert torch.allclose(gpu.rgb.cpu(), cpu.rgb, atol=1e-9)


def test_backface_culling_matches_reference_and_keeps_the_silhouette():
    import trimesh
    from deformable.cameras import NDCCameras, random_rotation_quats
    from deformable.rasterizer import soft_rasterize, soft_rasterize_reference
    sphere = trimesh.creation.icosphere(1)
    v = torch.tensor(sphere.vertices, dtype=torch.float64)[None] * torch.tensor([0.6, 0.4, 0.5], dtype=torch.float64)
    f = torch.tensor(sphere.faces, dtype=torch.long)
    q = random_rotation_quats(2, torch.Generator().manual_seed(0), dtype=torch.float64)
    cams = NDCCameras(torch.ones(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64), q)
    proj = cams.project(v.expand(2, -1, -1))
    tex = torch.rand(2, f.shape[0], 1, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    full = soft_rasterize(proj, f, 24, sigma=1e-5, face_textures=tex)
    fast = soft_rasterize(proj, f, 24, sigma=1e-5, face_textures=tex, cull_backfaces=True)
    ref = soft_rasterize_reference(proj, f, 24, sigma=1e-5, face_textures=tex, cull_backfaces=True)
    assert torch.allclose(fast.alpha, ref.alpha, atol=1e-6) and torch.allclose(fast.rgb, ref.rgb, atol=1e-6)
    assert fast.pairs < 0.65 * full.pairs
    # the silhouette (and the visible colour inside it) is the same; only the blur band differs slightly
    assert ((fast.alpha > 0.5) != (full.alpha > 0.5)).float().mean() < 0.01
    inside = fast.alpha > 0.99
    assert torch.allclose(fast.rgb[inside], full.rgb[inside], atol=1e-3)
