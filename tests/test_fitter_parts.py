"""Pieces of the collection fitter: softmin weights, losses, basis growth, per-row Adam, manifold steps."""
import math

import numpy as np
import pytest
import torch

from deformable.cameras import NDCCameras, quat_from_axis_angle, rotation_error_deg
from fitter.losses import balanced_mask_weight, edge_stretch_loss, mask_loss, pixel_l1_loss, soft_iou, ssim_loss
from fitter.model import (InstanceState, MorphableModel, fold_proportions, grow_basis, instance_shapes,
                          proportion_scales, split_gradient, state_shapes)
from fitter.multiplex import Multiplex, axis_angle_to_quat, softmin_weights
from fitter.row_adam import RowAdam
from fitter.sides import front_back_turn


def test_softmin_weights_follow_spec_normalisation():
    m = torch.tensor([[1.0, 2.0, 3.0, 11.0]])
    p = softmin_weights(m, None, 20.0)
    assert torch.allclose(p.sum(-1), torch.ones(1))
    # r = (0, .1, .2, 1) -> weights proportional to exp(-20 r)
    r = torch.tensor([0.0, 0.1, 0.2, 1.0])
    assert torch.allclose(p[0], torch.softmax(-20 * r, 0), atol=1e-4)
    # invariant to loss scale and offset: the temperature adapts to the spread
    assert torch.allclose(softmin_weights(5 * m + 3, None, 20.0), p, atol=1e-4)
    # with pixel losses the order can change
    px = torch.tensor([[4.0, 0.0, 4.0, 4.0]])
    assert softmin_weights(m, px, 20.0).argmax() == 1


def test_mask_loss_and_iou():
    mask = torch.zeros(8, 8)
    mask[2:6, 2:6] = 1
    dt = torch.zeros(8, 8)
    assert mask_loss(mask, mask, dt) == 0
    assert soft_iou(mask, mask) == 1
    off = torch.roll(mask, 2, dims=1)
    assert mask_loss(off, mask, dt) > 0 and abs(float(soft_iou(off, mask)) - 8 / 24) < 1e-6


def test_balanced_mask_weight_follows_the_residuals_between_a_twentieth_of_w_mask_and_w_mask():
    # pixel / mask = 30: a tenth of it, inside the bounds
    assert balanced_mask_weight(0.004, 0.12, 0.1, 10.0) == pytest.approx(3.0)
    # a mask residual twice as large halves the mask's weight
    assert balanced_mask_weight(0.008, 0.12, 0.1, 10.0) == pytest.approx(1.5)
    assert balanced_mask_weight(1e-9, 0.12, 0.1, 10.0) == 10.0          # a perfect silhouette: at most w_mask
    assert balanced_mask_weight(0.004, 0.0, 0.1, 10.0) == 0.5           # no pixel residual: not below w_mask / 20
    assert balanced_mask_weight(0.0, 0.12, 0.1, 4.0) == 4.0


def test_edge_stretch_loss_is_free_up_to_the_threshold_and_quadratic_beyond():
    # a triangle whose edges are 1, 1 and sqrt(2); its third vertex drawn out along y by a factor 4
    rest = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    edges = torch.tensor([[0, 1], [1, 2], [0, 2]])
    l0 = (rest[edges[:, 0]] - rest[edges[:, 1]]).norm(dim=-1)
    scaled = torch.stack([rest * 1.9, rest])              # every edge 1.9 times longer (free at 2), and at rest
    assert edge_stretch_loss(scaled, edges, l0, 2.0).item() == 0.0
    spike = rest.clone()
    spike[2, 1] = 4.0
    ratio = torch.tensor([1.0, math.sqrt(17.0) / math.sqrt(2.0), 4.0])
    expected = torch.relu(ratio - 2.0).pow(2).mean()
    v = spike[None].clone().requires_grad_(True)
    loss = edge_stretch_loss(v, edges, l0, 2.0)
    assert torch.isclose(loss, expected, rtol=1e-5)
    # the gradient against central differences, on the spike's tip
    loss.backward()
    eps = 1e-3
    for c in range(3):
        d = torch.zeros_like(spike)
        d[2, c] = eps
        fd = (edge_stretch_loss((spike + d)[None], edges, l0, 2.0) - edge_stretch_loss((spike - d)[None], edges, l0,
                                                                                      2.0)) / (2 * eps)
        assert abs(v.grad[0, 2, c].item() - fd.item()) < 1e-3, (c, v.grad[0, 2], fd)


def test_pixel_losses_zero_for_identical_and_positive_otherwise():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 16, 16, 3, generator=g)
    mask = torch.ones(2, 16, 16)
    assert pixel_l1_loss(img, img, mask).abs().max() < 1e-7
    assert ssim_loss(img, img, mask).abs().max() < 1e-5
    other = torch.rand(2, 16, 16, 3, generator=g)
    assert (pixel_l1_loss(other, img, mask) > 0.1).all() and (ssim_loss(other, img, mask) > 0.5).all()


def test_ssim_of_hypotheses_sharing_a_target_is_the_textbook_box_ssim_of_each():
    """Renders of K hypotheses share one target, whose statistics ssim_loss filters once: the result is the
    per-render box-window SSIM (average pooling, clipped at the border), as for a target copied per render."""
    from fitter.losses import box_filter_reference

    g = torch.Generator().manual_seed(2)
    B, K, S = 3, 4, 24
    rgb = torch.rand(B, K, S, S, 3, generator=g, dtype=torch.float64)
    img = torch.rand(B, 1, S, S, 3, generator=g, dtype=torch.float64)
    mask = (torch.rand(B, 1, S, S, generator=g, dtype=torch.float64) > 0.3).double()
    shared = ssim_loss(rgb, img, mask)
    expanded = ssim_loss(rgb, img.expand(B, K, S, S, 3).contiguous(), mask.expand(B, K, S, S).contiguous())
    torch.testing.assert_close(shared, expanded, rtol=0, atol=1e-12)
    luma = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64)
    for b in range(B):
        for k in range(K):
            m = mask[b, 0]
            x, y = ((rgb[b, k] @ luma) * m)[None, None], ((img[b, 0] @ luma) * m)[None, None]
            mu = lambda v: box_filter_reference(v, 7)  # noqa: E731
            mx, my = mu(x), mu(y)
            vx, vy, cxy = mu(x * x) - mx ** 2, mu(y * y) - my ** 2, mu(x * y) - mx * my
            c1, c2 = 0.01 ** 2, 0.03 ** 2
            ssim = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
            want = ((1 - ssim[0, 0]) * m).sum() / m.sum()
            assert abs(float(shared[b, k]) - float(want)) < 1e-9


def test_grow_basis_keeps_shapes_and_explains_residuals():
    g = torch.Generator().manual_seed(1)
    mean = torch.randn(30, 3, generator=g)
    model = MorphableModel.from_template(mean, 3, (4, 8), 2, torch.tensor([0.5, 0.5, 0.5]), generator=g)
    inst = InstanceState.zeros(20, model)
    direction = torch.randn(30, 3, generator=g)
    inst.residual = torch.randn(20, 1, 1, generator=g) * direction + 0.01 * torch.randn(20, 30, 3, generator=g)
    before = instance_shapes(model.mean, model.basis[:0], inst.coef[:, :0], inst.residual)
    frac = grow_basis(model, inst)
    after = instance_shapes(model.mean, model.basis[:1], inst.coef[:, :1], inst.residual)
    assert torch.allclose(before, after, atol=1e-5)
    assert frac > 0.95 and model.n_active == 1
    assert abs(float(inst.coef[:, 0].std()) - 1.0) < 1e-4


def test_row_adam_matches_torch_adam_on_full_batches_and_freezes_other_rows():
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(5, 3, generator=g, dtype=torch.float64)
    target = torch.randn(5, 3, generator=g, dtype=torch.float64)
    ref = x0.clone().requires_grad_(True)
    opt = torch.optim.Adam([ref], lr=0.1)
    mine = x0.clone()
    ra = RowAdam((5, 3), 0.1, dtype=torch.float64)
    rows = torch.arange(5)
    for _ in range(10):
        opt.zero_grad()
        ((ref - target) ** 2).sum().backward()
        opt.step()
        mine[rows] += ra.update(rows, 2 * (mine - target))
    assert torch.allclose(mine, ref.detach(), atol=1e-10)
    frozen = mine.clone()
    mine[torch.tensor([1])] += ra.update(torch.tensor([1]), torch.ones(1, 3, dtype=torch.float64))
    assert torch.equal(mine[0], frozen[0]) and not torch.equal(mine[1], frozen[1])


def test_proportions_scale_the_axes_by_factors_whose_product_is_one():
    g = torch.Generator().manual_seed(4)
    mean, basis = torch.randn(7, 3, generator=g), torch.randn(2, 7, 3, generator=g)
    coef, residual = torch.randn(3, 2, generator=g), torch.randn(3, 7, 3, generator=g)
    stretch = torch.randn(3, 3, generator=g)
    plain = instance_shapes(mean, basis, coef, residual)
    scales = proportion_scales(stretch)
    assert torch.allclose(scales.prod(1), torch.ones(3), atol=1e-6)
    assert torch.allclose(instance_shapes(mean, basis, coef, residual, stretch), plain * scales[:, None], atol=1e-6)
    assert torch.allclose(instance_shapes(mean, basis, coef, residual, stretch + 0.7), plain * scales[:, None],
                          atol=1e-6)                            # a uniform log scale is ignored
    model = MorphableModel(mean=mean, basis=basis, n_active=1, tex_mean=torch.zeros(3, 2, 2),
                           tex_basis=torch.zeros(1, 3, 2, 2))
    inst = InstanceState(coef=coef, residual=residual, tex_code=torch.zeros(3, 1), stretch=stretch)
    rows = torch.tensor([2, 0])
    expected = instance_shapes(mean, basis[:1], coef[rows, :1], residual[rows], stretch[rows])
    assert torch.allclose(state_shapes(model, inst, rows), expected)
    folded = fold_proportions(model, inst)
    assert folded.stretch is None and torch.equal(folded.coef, coef)
    assert torch.allclose(state_shapes(model, folded), state_shapes(model, inst), atol=1e-6)


def test_asymmetric_poses_apply_the_basis_with_opposite_signs_on_the_two_halves():
    from fitter.model import asymmetric_pose, state_verts, state_verts_and_mirror

    verts, _, sym = _icosphere_symmetry()
    g = torch.Generator().manual_seed(5)
    mean = torch.as_tensor(verts[np.concatenate((sym.plane, sym.left))], dtype=torch.float64)
    basis = sym.to_free(torch.randn(3, sym.n_verts, 3, generator=g, dtype=torch.float64))
    coef, asym = torch.randn(4, 3, generator=g, dtype=torch.float64), torch.randn(4, 3, generator=g, dtype=torch.float64)
    model = MorphableModel(mean=mean, basis=basis, n_active=2, tex_mean=torch.zeros(3, 2, 2, dtype=torch.float64),
                           tex_basis=torch.zeros(1, 3, 2, 2, dtype=torch.float64))
    inst = InstanceState(coef=coef, residual=torch.zeros(4, sym.n_free, 3, dtype=torch.float64),
                         tex_code=torch.zeros(4, 1), asym=asym)
    full = state_verts(model, inst, sym)
    symmetric = sym.to_full(state_shapes(model, inst))
    odd = full - symmetric
    assert torch.allclose(odd, asymmetric_pose(mean, basis[:2], asym[:, :2], sym))     # the active modes only
    # mirroring the instance negates its asymmetric pose, and a zero pose is the symmetric shape
    mirrored = InstanceState(coef=coef, residual=inst.residual, tex_code=inst.tex_code, asym=-asym)
    assert torch.allclose(sym.mirror_shape(full), state_verts(model, mirrored, sym), atol=1e-12)
    both = state_verts_and_mirror(model, inst, sym)                    # what the flip term and the bake render
    assert torch.equal(both[0], full) and torch.allclose(both[1], sym.mirror_shape(full), atol=1e-12)
    assert state_verts_and_mirror(model, InstanceState(coef=coef, residual=inst.residual, tex_code=inst.tex_code),
                                  sym)[1] is None
    zero = InstanceState(coef=coef, residual=inst.residual, tex_code=inst.tex_code, asym=torch.zeros_like(asym))
    assert torch.equal(state_verts(model, zero, sym), symmetric)
    # the basis acts unchanged away from the plane and fades to nothing on it
    x = torch.as_tensor(verts[:, 0])
    far = torch.as_tensor(sym.left)[x[sym.left] > 0.25 * x.max()]
    field = sym.to_full(torch.einsum("bm,mvc->bvc", asym[:, :2], basis[:2]))
    assert torch.allclose(odd[:, far], field[:, far])
    assert torch.all(odd[:, sym.plane] == 0)
    rows = torch.tensor([3, 1])
    assert torch.allclose(state_verts(model, inst, sym, rows), full[rows])


def test_axis_angle_quaternion_and_its_gradient_at_zero():
    omega = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    q = axis_angle_to_quat(omega)
    ref = quat_from_axis_angle(omega / omega.norm(), omega.norm())
    assert torch.allclose(q, ref, atol=1e-12)
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(axis_angle_to_quat, z)
    expected = torch.cat((torch.zeros(1, 3), 0.5 * torch.eye(3))).to(torch.float64)
    assert torch.allclose(jac, expected, atol=1e-9)


def test_prune_keeps_the_highest_weights():
    s = torch.ones(2, 6)
    t = torch.zeros(2, 6, 2)
    mp = Multiplex.from_grid(2, 3, 2, None, s, t)
    mp.weights = torch.tensor([[0.1, 0.5, 0.05, 0.2, 0.1, 0.05], [0.3, 0.0, 0.3, 0.1, 0.2, 0.1]])
    pr = mp.prune(2)
    assert pr.k == 2
    assert torch.allclose(pr.weights.sum(1), torch.ones(2))
    kept = rotation_error_deg(pr.q[0, 0], mp.q[0, 1])
    assert kept < 1e-3
    assert math.isclose(float(pr.weights[0, 0]), 0.5 / 0.7, rel_tol=1e-5)


def test_prune_carries_each_hypothesis_its_own_codes_and_light():
    mp = Multiplex.from_grid(2, 3, 2, None, torch.ones(2, 6), torch.zeros(2, 6, 2))
    assert "coef" not in mp.tensors()                  # shared codes: nothing per hypothesis to carry
    mp.start_own_codes(torch.tensor([[1.0, 2.0], [3.0, 4.0]]), torch.tensor([[5.0], [6.0]]))
    mp.coef += torch.arange(6.0)[None, :, None]        # tell the hypotheses apart
    mp.light = torch.arange(36.0).reshape(2, 6, 3)
    mp.weights = torch.tensor([[0.1, 0.5, 0.05, 0.2, 0.1, 0.05], [0.3, 0.0, 0.1, 0.4, 0.1, 0.1]])
    pr = mp.prune(2)
    assert pr.coef.shape == (2, 2, 2) and pr.tex_code.shape == (2, 2, 1)
    assert pr.coef[0].tolist() == [[2.0, 3.0], [4.0, 5.0]]          # hypotheses 1 and 3 of instance 0
    assert pr.coef[1].tolist() == [[6.0, 7.0], [3.0, 4.0]]          # 3 and 0 of instance 1
    assert pr.light[1, 0].tolist() == mp.light[1, 3].tolist()
    assert pr.tex_code[:, :, 0].tolist() == [[5.0, 5.0], [6.0, 6.0]]


def test_split_gradient_has_the_own_value_and_gradient_plus_the_weighted_shared_one():
    a, b = torch.tensor(2.0, requires_grad=True), torch.tensor(3.0, requires_grad=True)
    w = torch.tensor(0.25)
    y = split_gradient(a.detach() * b, a * b.detach(), w)       # a is shared, b is the hypothesis's own
    assert float(y.detach()) == 6.0
    (y ** 2).backward()
    assert math.isclose(float(b.grad), 2 * 6.0 * 2.0)           # d(ab)^2/db, unweighted
    assert math.isclose(float(a.grad), 0.25 * 2 * 6.0 * 3.0)    # d(ab)^2/da, weighted


def test_prune_with_suppression_keeps_distinct_hypotheses():
    mp = Multiplex.from_grid(1, 8, 5, None, torch.ones(1, 40), torch.zeros(1, 40, 2))
    w = torch.full((1, 40), 0.001)
    w[0, 0], w[0, 1], w[0, 20] = 0.5, 0.4, 0.1     # 1 is a grid neighbour of 0 (30 degrees of elevation apart)
    mp.weights = w / w.sum()
    plain = mp.prune(2)
    nms = mp.prune(2, min_angle=40.0)
    assert float(plain.pairwise_angles()[0, 0, 1]) < 31.0
    assert float(nms.pairwise_angles()[0, 0, 1]) >= 40.0
    assert rotation_error_deg(nms.q[0, 1], mp.q[0, 20]) < 1e-3


def test_box_filter_matches_average_pooling():
    from fitter.losses import box_filter, box_filter_reference
    x = torch.rand(3, 2, 17, 12, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    for w in (3, 7):
        assert torch.allclose(box_filter(x, w), box_filter_reference(x, w), atol=1e-12)


def _icosphere_symmetry():
    import trimesh

    from deformable.symmetry import find_symmetry

    ico = trimesh.creation.icosphere(subdivisions=2)
    verts, faces = np.asarray(ico.vertices), np.asarray(ico.faces)
    return verts, faces, find_symmetry(verts, 0, faces=faces)


def test_smooth_modes_are_symmetric_smooth_and_scaled():
    from deformable.laplacian import graph_laplacian
    from fitter.model import smooth_modes

    verts, faces, sym = _icosphere_symmetry()
    L = graph_laplacian(faces, len(verts))
    g = torch.Generator().manual_seed(3)
    modes = smooth_modes(L, sym, 4, 0.3, g)                           # (4, P+L, 3)
    assert modes.shape == (4, sym.n_free, 3)
    assert torch.allclose(modes.reshape(4, -1).norm(dim=1), torch.full((4,), 0.3, dtype=modes.dtype))
    full = sym.to_full(modes)                                        # (4, V, 3)
    assert sym.max_asymmetry(full) < 1e-12
    # smooth: far less Laplacian energy than white noise of the same norm
    noise = torch.randn(full.shape, generator=g, dtype=full.dtype)
    noise = noise / noise.reshape(4, -1).norm(dim=1)[:, None, None] * full.reshape(4, -1).norm(dim=1)[:, None, None]
    Ld = torch.as_tensor(L.toarray())
    energy = lambda X: float(torch.einsum("uv,mvc->muc", Ld, X).pow(2).sum())  # noqa: E731
    assert energy(full) < 0.05 * energy(noise)
    # reproducible from the generator's seed
    assert torch.equal(modes, smooth_modes(L, sym, 4, 0.3, torch.Generator().manual_seed(3)))


def test_grow_basis_without_residuals_activates_the_initial_mode():
    g = torch.Generator().manual_seed(2)
    mean = torch.randn(30, 3, generator=g)
    init = torch.randn(3, 30, 3, generator=g)
    model = MorphableModel.from_template(mean, 3, (4, 8), 2, torch.tensor([0.5, 0.5, 0.5]), generator=g, basis=init)
    inst = InstanceState.zeros(10, model)
    assert grow_basis(model, inst) == 0.0 and model.n_active == 1
    assert torch.equal(model.basis, init) and not inst.coef.any()


def test_offset_cameras_identity_at_zero_and_rotate_by_the_offset_angle():
    from deformable.cameras import NDCCameras, random_rotation_quats
    from fitter.multiplex import offset_cameras

    g = torch.Generator().manual_seed(5)
    q = random_rotation_quats(6, g, torch.float64).view(2, 3, 4)
    s, t = torch.rand(2, 3, dtype=torch.float64) + 0.5, torch.randn(2, 3, 2, dtype=torch.float64)
    z3, z2, z1 = torch.zeros(2, 3, 3, dtype=torch.float64), torch.zeros(2, 3, 2, dtype=torch.float64), \
        torch.zeros(2, 3, dtype=torch.float64)
    c0 = offset_cameras(NDCCameras(s, t, q), z3, z2, z1)
    s0, t0, q0 = c0.s, c0.t, c0.q
    assert torch.equal(s0, s) and torch.equal(t0, t) and torch.allclose(q0, q, atol=1e-15)
    d_rot = torch.randn(2, 3, 3, generator=g, dtype=torch.float64) * 0.3
    d_trans = torch.randn(2, 3, 2, generator=g, dtype=torch.float64)
    d_scale = torch.randn(2, 3, generator=g, dtype=torch.float64)
    c1 = offset_cameras(NDCCameras(s, t, q), d_rot, d_trans, d_scale)
    s1, t1, q1 = c1.s, c1.t, c1.q
    torch.testing.assert_close(s1, s * torch.exp(d_scale))
    torch.testing.assert_close(t1, t + d_trans)
    torch.testing.assert_close(rotation_error_deg(q1, q), torch.rad2deg(d_rot.norm(dim=-1)))


def test_silhouette_matched_cameras_recover_the_roll_scale_and_translation_of_a_tilted_view():
    from deformable.cameras import NDCCameras, multiplex_grid, quat_from_azelcr, quat_mul
    from deformable.rasterizer import soft_rasterize
    from deformable.template import icosphere
    from fitter.multiplex import silhouette_matched_cameras

    v, f = icosphere(3)
    v = v * np.array([0.5, 1.0, 0.4])
    v[:, 2] += 0.5 * np.clip(-v[:, 1] - 0.4, 0, None)  # a raised front: no view is its own 180-degree roll
    verts, faces = torch.tensor(v, dtype=torch.float32), torch.tensor(f)
    q = multiplex_grid(8, 5, None)
    k = torch.tensor([13, 22, 6])
    roll = torch.deg2rad(torch.tensor([45.0, -30.0, 60.0]))
    zero = torch.zeros(3)
    q_true = quat_mul(quat_from_azelcr(zero, zero, roll), q[k])
    s_true, t_true = torch.tensor([0.6, 0.4, 0.5]), torch.tensor([[0.1, -0.2], [-0.3, 0.1], [0.0, 0.2]])
    masks = (soft_rasterize(NDCCameras(s_true, t_true, q_true).project(verts[None].expand(3, -1, -1)), faces, 64,
                            sigma=1e-5).alpha > 0.5).float()                  # binary, as a user's masks
    s, t, q_n, score = silhouette_matched_cameras(verts, faces, q, masks)
    rows = torch.arange(3)
    assert float(score[rows, k].min()) > 0.97                                 # the true view, rolled, matches
    assert float(rotation_error_deg(q_n[rows, k], q_true).max()) < 1.0       # rolls are multiples of 15 degrees
    assert torch.allclose(s[rows, k], s_true, rtol=0.06)
    assert torch.allclose(t[rows, k], t_true, atol=0.03)
    # without the roll search the same views are 30 to 60 degrees off
    assert float(rotation_error_deg(q[k], q_true).min()) > 29.0


def test_roll_dice_gain_is_large_for_a_tilted_view_and_zero_for_a_grid_view():
    from deformable.cameras import NDCCameras, multiplex_grid, quat_from_azelcr, quat_mul
    from deformable.rasterizer import soft_rasterize
    from deformable.template import icosphere
    from fitter.multiplex import TILTED_ROLL_GAIN, roll_dice_gain

    v, f = icosphere(3)
    v = v * np.array([0.5, 1.0, 0.4])
    v[:, 2] += 0.5 * np.clip(-v[:, 1] - 0.4, 0, None)
    verts, faces = torch.tensor(v, dtype=torch.float32), torch.tensor(f)
    q = multiplex_grid(8, 5, None)
    k = torch.tensor([13, 13, 22])
    roll = torch.deg2rad(torch.tensor([45.0, 0.0, 0.0]))            # one tilted view, two grid views
    q_true = quat_mul(quat_from_azelcr(torch.zeros(3), torch.zeros(3), roll), q[k])
    cams = NDCCameras(torch.tensor([0.6, 0.5, 0.5]), torch.zeros(3, 2), q_true)
    masks = (soft_rasterize(cams.project(verts[None].expand(3, -1, -1)), faces, 64, sigma=1e-5).alpha > 0.5).float()
    gain = roll_dice_gain(verts, faces, q, masks)
    assert float(gain[0]) > 2 * TILTED_ROLL_GAIN
    assert float(gain[1:].max()) < 0.2 * TILTED_ROLL_GAIN and float(gain.min()) >= 0


def test_front_back_turn_is_a_half_turn_about_up_and_its_own_inverse():
    q = torch.nn.functional.normalize(torch.randn(5, 4, generator=torch.Generator().manual_seed(0)), dim=-1)
    cams = NDCCameras(torch.rand(5) + 0.5, torch.randn(5, 2), q)
    turned = front_back_turn(cams)
    assert torch.allclose(rotation_error_deg(turned.q, q), torch.full((5,), 180.0), atol=1e-3)
    assert torch.allclose(rotation_error_deg(front_back_turn(turned).q, q), torch.zeros(5), atol=1e-2)
    # the object's up axis (z) is seen where it was, its forward axis (-y) where its back was
    R, Rt = cams.rotations(), turned.rotations()
    z, y = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.0, 1.0, 0.0])
    assert torch.allclose(Rt @ z, R @ z, atol=1e-5) and torch.allclose(Rt @ y, -(R @ y), atol=1e-5)
    assert torch.equal(turned.s, cams.s) and torch.equal(turned.t, cams.t)
