"""Tests of the compiled CPU rasteriser (deformable.rasterizer_compiled) against the pure-torch path and the
dense reference: images, pair counts and gradients (vertices and textures), silhouette and textured, in float32
and float64, plus finite differences on a tiny case."""
from __future__ import annotations

import os
import warnings

import pytest
import torch
import trimesh

from deformable import rasterizer as rz
from deformable import rasterizer_compiled as rc
from deformable.cameras import NDCCameras, random_rotation_quats

if not rc.available():
    pytest.skip(f"compiled rasterizer unavailable: {rc.build_error()}", allow_module_level=True)

F64 = torch.float64


def compiled(verts, faces, S, sigma=1e-4, gamma=1e-2, face_textures=None, eps=1e-4, cull_backfaces=False, tile=None):
    faces, T = rz._check_inputs(verts, faces, S, sigma, gamma, face_textures, eps, "test")
    kw = {} if tile is None else {"tile": tile}
    return rc.soft_rasterize_compiled(verts, faces, S, sigma, gamma, face_textures, eps, cull_backfaces, T, **kw)


def pure_torch(*args, **kwargs):
    old = os.environ.get("CMFIT_RASTERIZER")
    os.environ["CMFIT_RASTERIZER"] = "torch"
    try:
        return rz.soft_rasterize(*args, **kwargs)
    finally:
        if old is None:
            del os.environ["CMFIT_RASTERIZER"]
        else:
            os.environ["CMFIT_RASTERIZER"] = old


def render_and_grad(fn, verts, faces, S, tex=None, seed=0, **kw):
    """Images, and gradients of a random linear loss w.r.t. the vertices (and textures)."""
    v = verts.clone().requires_grad_()
    t = None if tex is None else tex.clone().requires_grad_()
    out = fn(v, faces, S, face_textures=t, **kw)
    g = torch.Generator().manual_seed(seed)
    # Weights drawn in float64 whatever the dtype, so that float32 and float64 runs share one loss.
    loss = (out.alpha * torch.randn(out.alpha.shape, generator=g, dtype=F64).to(v.dtype)).sum()
    if t is not None:
        loss = loss + (out.rgb * torch.randn(out.rgb.shape, generator=g, dtype=F64).to(v.dtype)).sum()
    grads = torch.autograd.grad(loss, (v,) if t is None else (v, t))
    return out, [x.detach() for x in grads]


def random_mesh(B, V, F, seed, dtype, spread=0.7, offset=0.0):
    g = torch.Generator().manual_seed(seed)
    verts = ((torch.rand(B, V, 3, generator=g, dtype=F64) * 2 - 1) * spread + offset).to(dtype)
    faces = torch.stack([torch.randperm(V, generator=g)[:3] for _ in range(F)])
    return verts, faces, g


def sphere_views(B, subdivisions, dtype, seed=0, scale=0.8):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = torch.tensor(mesh.vertices, dtype=F64)
    x, y, z = v.unbind(-1)
    v = v * (1 + 0.15 * torch.sin(3 * x) * torch.cos(2 * y) + 0.1 * torch.sin(4 * z))[:, None]
    v = v / v.norm(dim=-1).max()
    q = random_rotation_quats(B, torch.Generator().manual_seed(seed), dtype=F64)
    verts = NDCCameras(torch.full((B,), scale, dtype=F64), torch.zeros(B, 2, dtype=F64), q).project(v)
    return verts.to(dtype), torch.tensor(mesh.faces, dtype=torch.long)


def assert_close(a, b, atol, rtol_of_max=0.0, what=""):
    a, b = a.detach(), b.detach()
    scale = max(1.0, float(b.abs().max())) if rtol_of_max else 1.0
    err = float((a - b).abs().max())
    assert err <= atol * scale, f"{what}: max error {err:.3g} > {atol * scale:.3g}"


TOL = {F64: dict(img=1e-12, grad=1e-10), torch.float32: dict(img=2e-5, grad=2e-4)}


# ----------------------------------------------------------------------------------------------------------------
# Against the pure-torch path and the dense reference
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("texture", [None, "per_batch", "shared"])
@pytest.mark.parametrize("cull", [False, True])
def test_matches_torch_and_reference(dtype, texture, cull):
    verts, faces, g = random_mesh(B=3, V=12, F=16, seed=3, dtype=dtype)
    faces[0] = torch.tensor([1, 1, 2])  # a zero-length edge (and zero area)
    verts[:, 11] = 0.5 * (verts[:, 9] + verts[:, 10])
    faces[1] = torch.tensor([9, 11, 10])  # zero area without a repeated index
    verts[:, 8, :2] += 0.9  # faces partly outside the image
    tex = None
    if texture is not None:
        tex = torch.rand(3 if texture == "per_batch" else 1, 16, 9, 3, generator=g, dtype=F64).to(dtype)
    kw = dict(sigma=2e-3, gamma=3e-2, cull_backfaces=cull)
    S = 37  # not a multiple of the tile size
    c, gc = render_and_grad(compiled, verts, faces, S, tex, **kw)
    t, gt = render_and_grad(pure_torch, verts, faces, S, tex, **kw)
    r, gr = render_and_grad(rz.soft_rasterize_reference, verts, faces, S, tex, **kw)
    tol = TOL[dtype]
    assert c.alpha.dtype == dtype and c.alpha.shape == (3, S, S)
    assert c.pairs == t.pairs > 0
    assert_close(c.alpha, t.alpha, tol["img"], what="alpha vs torch")
    if tex is not None:
        assert c.rgb.shape == (3, S, S, 3)
        # float32 colours: a texel lookup on a cell boundary may go either way (rounding decides the cell).
        diff = (c.rgb - t.rgb).detach().abs().amax(-1)
        assert float((diff > tol["img"]).double().mean()) <= (0 if dtype == F64 else 2e-3), "rgb vs torch"
    # The collinear face's edges overlap, so its closest edge is an exact tie everywhere (a kink, where each
    # implementation splits the gradient its own way): its vertices are only checked for finiteness.
    smooth = torch.ones(12, dtype=torch.bool)
    smooth[[9, 10, 11]] = False
    for a, b, name in zip(gc, gt, ("verts", "textures")):
        if name == "verts":
            a, b = a[:, smooth], b[:, smooth]
        assert_close(a, b, tol["grad"], rtol_of_max=True, what=f"d/d{name} vs torch")
    if dtype == torch.float32:
        return  # in float32 the collinear face's winding (culling) and texel cells are decided by rounding
    assert c.pairs == r.pairs
    assert_close(c.alpha, r.alpha, tol["img"], what="alpha vs reference")
    if tex is not None:
        # The reference keeps the softmax weights below exp(-30) of the nearest, which the fast paths drop.
        assert_close(c.rgb, r.rgb, 1e-9, what="rgb vs reference")
    for a, b, name in zip(gc, gr, ("verts", "textures")):
        assert torch.isfinite(a).all()
        if name == "verts":
            a, b = a[:, smooth], b[:, smooth]
        assert_close(a, b, 1e-9, rtol_of_max=True, what=f"d/d{name} vs reference")


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_icosphere_bench_case_matches_torch(dtype):
    """The case bench/render.py times (1280-face icosphere at 128 px), B = 2."""
    verts, faces = sphere_views(2, 3, dtype)
    tex = torch.rand(2, faces.shape[0], 36, 3, generator=torch.Generator().manual_seed(1), dtype=dtype)
    for tx in (None, tex):
        c, gc = render_and_grad(compiled, verts, faces, 128, tx)
        t, gt = render_and_grad(pure_torch, verts, faces, 128, tx)
        assert abs(c.pairs - t.pairs) <= (0 if dtype == F64 else 20)
        assert c.pairs > 50000
        tol = TOL[dtype]
        assert_close(c.alpha, t.alpha, tol["img"], what="alpha")
        for a, b in zip(gc, gt):
            assert_close(a, b, tol["grad"], rtol_of_max=True, what="grad")
        if tx is not None:
            # Texel lookups sit on cell boundaries for a few pixels in float32 (rounding decides the cell);
            # everywhere else the colours agree to rounding.
            diff = (c.rgb - t.rgb).detach().abs().amax(-1)
            if dtype == F64:
                assert float(diff.max()) < 1e-9
            else:
                assert float((diff > 1e-4).double().mean()) < 1e-3 and float(diff.median()) < 1e-6


def test_float32_agrees_with_float64():
    verts, faces = sphere_views(2, 2, F64, seed=4)
    tex = torch.rand(2, faces.shape[0], 4, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    a = compiled(verts, faces, 48, face_textures=tex)
    b = compiled(verts.float(), faces, 48, face_textures=tex.float())
    assert float((a.alpha - b.alpha.double()).abs().max()) < 1e-3
    assert float((a.rgb - b.rgb.double()).abs().amax(-1).median()) < 1e-5


@pytest.mark.parametrize("tile", [8, 32])
def test_tile_size_does_not_change_results(tile):
    verts, faces = sphere_views(2, 2, F64, seed=5)
    tex = torch.rand(1, faces.shape[0], 9, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    a, ga = render_and_grad(compiled, verts, faces, 40, tex)
    b, gb = render_and_grad(lambda *x, **k: compiled(*x, tile=tile, **k), verts, faces, 40, tex)
    assert a.pairs == b.pairs
    assert torch.allclose(a.alpha, b.alpha, atol=1e-14) and torch.allclose(a.rgb, b.rgb, atol=1e-14)
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y, atol=1e-11)


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("n_tex", [1, 2])
def test_threads_do_not_change_results(threads, n_tex):
    verts, faces = sphere_views(2, 2, F64, seed=6)
    tex = torch.rand(n_tex, faces.shape[0], 4, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        a, ga = render_and_grad(compiled, verts, faces, 33, tex)
        torch.set_num_threads(threads)  # 3 > B: (b, tile) units with per-thread gradient buffers
        b, gb = render_and_grad(compiled, verts, faces, 33, tex)
    finally:
        torch.set_num_threads(n)
    assert a.pairs == b.pairs and torch.equal(a.alpha, b.alpha) and torch.equal(a.rgb, b.rgb)
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y, atol=1e-12)


def test_gradcheck_tiny_case():
    torch.manual_seed(1)
    verts = (torch.rand(2, 5, 3, dtype=F64) * 1.2 - 0.6).requires_grad_()
    faces = torch.tensor([[0, 1, 2], [2, 3, 4], [0, 3, 1]])
    assert torch.autograd.gradcheck(lambda v: compiled(v, faces, 9, sigma=3e-2).alpha, (verts,),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)
    # Per-face constant colours (texel switches are jumps, not slopes); fast mode, as tests/test_rasterizer.py
    # (a full Jacobian meets the clipping kinks of the barycentrics, for the pure-torch path as well).
    flat = torch.rand(2, 3, 1, 3, dtype=F64).expand(-1, -1, 4, -1).contiguous()
    assert torch.autograd.gradcheck(
        lambda v: tuple(getattr(compiled(v, faces, 9, sigma=3e-2, gamma=0.3, face_textures=flat), k)
                        for k in ("alpha", "rgb")), (verts,), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)
    tex = torch.rand(1, 3, 4, 3, dtype=F64).requires_grad_()  # shared by the batch
    assert torch.autograd.gradcheck(
        lambda t: compiled(verts.detach(), faces, 9, sigma=3e-2, gamma=0.3, face_textures=t).rgb, (tex,),
        eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_mesh_outside_and_partial_losses():
    verts, faces, _ = random_mesh(B=2, V=10, F=12, seed=7, dtype=F64, offset=5.0)
    v = verts.clone().requires_grad_()
    tex = torch.rand(2, 12, 4, 3, dtype=F64).requires_grad_()
    out = compiled(v, faces, 16, face_textures=tex)
    assert out.pairs == 0 and float(out.alpha.detach().abs().max()) == 0 and float(out.rgb.detach().abs().max()) == 0
    gv, gt = torch.autograd.grad(out.alpha.sum() + out.rgb.sum(), (v, tex))
    assert torch.equal(gv, torch.zeros_like(gv)) and torch.equal(gt, torch.zeros_like(gt))
    # A loss of the colour alone, and of the silhouette alone, through the textured render.
    verts, faces, _ = random_mesh(B=2, V=10, F=12, seed=8, dtype=F64)
    for key in ("rgb", "alpha"):
        c, gc = (lambda o: (o, torch.autograd.grad(getattr(o, key).square().sum(), v)))(
            compiled(v := verts.clone().requires_grad_(), faces, 20, sigma=2e-3, face_textures=tex.detach()))
        t = pure_torch(w := verts.clone().requires_grad_(), faces, 20, sigma=2e-3, face_textures=tex.detach())
        (gt,) = torch.autograd.grad(getattr(t, key).square().sum(), w)
        assert torch.allclose(gc[0], gt, atol=1e-10)


def test_dispatch_and_backend(monkeypatch):
    verts, faces, _ = random_mesh(B=1, V=8, F=6, seed=9, dtype=torch.float32)
    monkeypatch.delenv("CMFIT_RASTERIZER", raising=False)
    assert rz.backend("cpu").startswith("compiled C++")
    assert rz.backend("cpu", torch.float16) == "pure torch"
    monkeypatch.setenv("CMFIT_RASTERIZER", "torch")
    assert rz.backend("cpu") == "pure torch"
    a = rz.soft_rasterize(verts, faces, 16, sigma=1e-3).alpha
    monkeypatch.setenv("CMFIT_RASTERIZER", "compiled")
    b = rz.soft_rasterize(verts, faces, 16, sigma=1e-3).alpha
    assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(RuntimeError, match="compiled"):
        rz.soft_rasterize(verts.half(), faces, 16)
    monkeypatch.setenv("CMFIT_RASTERIZER", "bogus")
    with pytest.raises(ValueError, match="CMFIT_RASTERIZER"):
        rz.soft_rasterize(verts, faces, 16)


def test_failed_build_warns_once_and_falls_back(monkeypatch, tmp_path):
    monkeypatch.setattr(rc, "_LIB", None)
    monkeypatch.setattr(rc, "_ERROR", None)
    monkeypatch.setattr(rc, "_WARNED", False)
    monkeypatch.setenv("CMFIT_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "definitely-not-a-compiler")
    monkeypatch.delenv("CMFIT_RASTERIZER", raising=False)
    verts, faces, _ = random_mesh(B=1, V=8, F=6, seed=10, dtype=F64)
    with pytest.warns(RuntimeWarning, match="pure-torch"):
        a = rz.soft_rasterize(verts, faces, 16, sigma=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = rz.soft_rasterize(verts, faces, 16, sigma=1e-3)
    assert torch.equal(a.alpha, b.alpha)
    assert rz.backend("cpu") == "pure torch"
    monkeypatch.setenv("CMFIT_RASTERIZER", "compiled")
    with pytest.raises(RuntimeError, match="unavailable"):
        rz.soft_rasterize(verts, faces, 16)
