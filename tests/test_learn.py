"""Amortisation (learn/): camera loss, augmentation with exact cameras, the networks, training, predict, compare.

Everything runs on a tiny synthetic category built here with the soft rasteriser (an x-symmetric, front/back
asymmetric blob, 8 instances of 96 x 128 px with known cameras), and a RUN written from its ground truth through
``fitter.results.outputs.write_run``, so the tests do not need the fitter to converge.
"""
from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
import torch

from deformable.cameras import (NDCCameras, PixelCamera, base_quaternion, quat_from_azelcr,
                                quat_mul, quat_to_matrix,
                                random_rotation_quats, rotation_error_deg)
from deformable.io import load_mesh, save_obj
from deformable.rasterizer import soft_rasterize
from deformable.template import icosphere, load_template
from deformable.uv import face_texel_uv, sample_face_textures, uv_grid_sphere_points
from fitter.inputs.collection import load_collection, write_cameras_json
from fitter.config import FitConfig
from fitter.model import InstanceState, MorphableModel
from learn.data import NO_AUGMENTATION, Augmentation, CropBank, mirrored_code_map, target_cameras
from learn.encoder import Encoder
from learn.losses import camera_loss, quaternion_loss
from learn.novel_views import NovelViewSettings, render_novel_views

H_IMG, W_IMG = 96, 128
N_INST, N_TEST = 8, 2


pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------------------------------------------
# The tiny synthetic category
# ----------------------------------------------------------------------------------------------------------------
def _blob() -> tuple[np.ndarray, np.ndarray]:
    """Symmetric about x = 0, different front (-y, a raised head) and back (+y, a low tail), top and bottom."""
    v, f = icosphere(2)
    x, y, z = v.T
    head = 0.35 * np.exp(-((y + 0.6) ** 2) / 0.08) * (z > -0.2)
    return np.stack((0.45 * x, 1.0 * y, 0.35 * z + head), axis=1), f


def _render_pixel(verts: np.ndarray, faces: np.ndarray, cam: PixelCamera, hw, uv=None, sphere=None, texels=4):
    """Near-hard render of a mesh seen by a pixel camera on the (H, W) image: alpha (H, W), rgb (H, W, 3) or None."""
    H, W = hw
    S = max(H, W)
    ndc = cam.project_canvas_ndc(verts, S)
    f = torch.as_tensor(faces, dtype=torch.long)
    ft = None
    if uv is not None:
        tuv = face_texel_uv(torch.as_tensor(sphere, dtype=torch.float32), f, texels)
        ft = sample_face_textures(torch.as_tensor(uv, dtype=torch.float32).permute(2, 0, 1)[None], tuv)
    out = soft_rasterize(torch.as_tensor(ndc, dtype=torch.float32)[None], f, S, sigma=1e-6, gamma=1e-4,
                         face_textures=ft)
    alpha = out.alpha[0, :H, :W].numpy()
    rgb = None if out.rgb is None else out.rgb[0, :H, :W].numpy()
    return alpha, rgb


# the toy RUN's fit settings; decoders of it render as that fit did
TOY_FIT = FitConfig(size=64, uv_size=(16, 32), texels=4)


def _decoder(model: MorphableModel, tmpl):
    from learn.decoder import MeshDecoder

    return MeshDecoder(model, tmpl, TOY_FIT.texels, TOY_FIT.sigma, TOY_FIT.gamma)


def _toy_model(tmpl) -> MorphableModel:
    free = torch.as_tensor(tmpl.free_verts(), dtype=torch.float32)
    basis = torch.stack((free * torch.tensor([0.0, 0.15, 0.0]), free * torch.tensor([0.12, 0.0, 0.12])))
    Huv, Wuv = 16, 32
    pts = uv_grid_sphere_points(Huv, Wuv)                                   # (H, W, 3)
    head = torch.sigmoid(-4.0 * pts[..., 1])                                # -Y (head) bright
    col = torch.stack((0.2 + 0.7 * head, 0.3 + 0.2 * pts[..., 2], 0.8 - 0.6 * head), dim=0).clamp(0.05, 0.95)
    tex_mean = torch.logit(col)
    tex_basis = torch.stack((torch.ones(3, Huv, Wuv) * torch.tensor([1.0, 0.0, -1.0]).view(3, 1, 1),
                             pts[..., 2].expand(3, -1, -1) * 1.5))
    return MorphableModel(mean=free, basis=basis, n_active=2, tex_mean=tex_mean, tex_basis=tex_basis)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A collection with ground truth, and a RUN holding the ground truth as its 'fit'."""
    from fitter.optimize import CollectionFitter
    from fitter.results.outputs import write_run
    from fitter.inputs.preprocess import prepare
    from learn.warmstart import fit_state_from_cameras

    root = tmp_path_factory.mktemp("learn")
    coll, run = root / "coll", root / "run"
    for d in ("images", "masks", "gt"):
        (coll / d).mkdir(parents=True)
    v, f = _blob()
    save_obj(root / "blob.obj", v, f)
    tmpl = load_template(root / "blob.obj")
    assert not tmpl.homogenised
    save_obj(coll / "template.obj", tmpl.verts, tmpl.faces)
    model = _toy_model(tmpl)
    dec = _decoder(model, tmpl)
    g = torch.Generator().manual_seed(3)
    coef = 0.7 * torch.randn(N_INST, 2, generator=g)
    code = 0.7 * torch.randn(N_INST, 2, generator=g)
    inst = InstanceState(coef=coef, residual=torch.zeros(N_INST, *model.mean.shape), tex_code=code)
    verts = dec.full_verts(inst.coef, inst.residual).numpy()
    uvs = dec.textures(inst.tex_code).permute(0, 2, 3, 1).numpy()
    az = torch.linspace(-170, 170, N_INST)[torch.randperm(N_INST, generator=g)]
    el = torch.empty(N_INST).uniform_(-30, 30, generator=g)
    q = quat_mul(quat_from_azelcr(torch.deg2rad(az), torch.deg2rad(el), torch.zeros(N_INST)), base_quaternion())
    rng = np.random.default_rng(0)
    ids, cams = [f"toy_{i}" for i in range(N_INST)], {}
    for i, name in enumerate(ids):
        cam = PixelCamera(quat_to_matrix(q[i].double()).numpy(), 26.0 + 3 * rng.random(),
                          np.array([W_IMG / 2 + rng.uniform(-10, 10), H_IMG / 2 + rng.uniform(-6, 6)]))
        alpha, rgb = _render_pixel(verts[i], tmpl.faces, cam, (H_IMG, W_IMG), uvs[i], tmpl.sphere)
        bg = 0.5 + 0.1 * rng.standard_normal((H_IMG, W_IMG, 3))
        img = rgb * alpha[..., None] + bg * (1 - alpha[..., None])
        from PIL import Image
        Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)).save(coll / "images" / f"{name}.png")
        Image.fromarray(((alpha > 0.5) * 255).astype(np.uint8)).save(coll / "masks" / f"{name}.png")
        save_obj(coll / "gt" / f"{name}.obj", verts[i], tmpl.faces)
        cams[name] = cam
    write_cameras_json(coll / "cameras.json", cams)
    (coll / "splits.json").write_text(json.dumps({"train": ids[:-N_TEST], "test": ids[-N_TEST:]}))
    col = load_collection(coll)
    train = col.subset("train")
    cfg = TOY_FIT
    data, skipped = prepare(col, train, size=64, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(tmpl, data, cfg, progress=False)
    rows = [ids.index(i) for i in train]
    tr = InstanceState(coef=inst.coef[rows], residual=inst.residual[rows], tex_code=inst.tex_code[rows])
    state = fit_state_from_cameras(fitter, model, [[cams[i]] for i in train], tr)
    write_run(run, tmpl, data.crops, state, train, cfg, skipped)
    return {"coll": coll, "run": run, "tmpl": tmpl, "model": model, "cams": cams, "verts": dict(zip(ids, verts)),
            "ids": ids, "train": train, "test": col.subset("test"), "fitter": fitter, "state": state}


@pytest.fixture(scope="module")
def trained(toy):
    """A tiny network trained for a few epochs on the toy RUN."""
    from learn.train import TrainConfig, train_amortized

    cfg = TrainConfig(epochs=12, batch_size=6, lr=3e-3, size=64, width=8, render_size=32, aug_scale=0.05,
                      aug_jitter=0.03, novel_views=0)
    summary = train_amortized(toy["run"], toy["coll"], config=cfg, progress=False)
    return cfg, summary


def _hard_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum() / max((a | b).sum(), 1))


# ----------------------------------------------------------------------------------------------------------------
# Losses and networks
# ----------------------------------------------------------------------------------------------------------------
def test_quaternion_loss_is_sign_invariant_and_zero_only_for_the_same_rotation():
    g = torch.Generator().manual_seed(0)
    q, p = random_rotation_quats(64, g, torch.float64), random_rotation_quats(64, g, torch.float64)
    base = quaternion_loss(q, p)
    for a, b in ((-q, p), (q, -p), (-q, -p)):
        torch.testing.assert_close(quaternion_loss(a, b), base, rtol=0, atol=1e-12)
    assert torch.all(quaternion_loss(q, q).abs() < 1e-12) and torch.all(quaternion_loss(q, -q).abs() < 1e-12)
    assert torch.all(quaternion_loss(3.0 * q, q).abs() < 1e-12)  # unnormalised predictions are fine
    # 1 - cos(theta / 2): positive for every other rotation, monotone in the angle
    theta = torch.deg2rad(rotation_error_deg(q, p))
    torch.testing.assert_close(base, 1 - torch.cos(theta / 2), rtol=0, atol=1e-9)
    assert torch.all(base[theta > 1e-3] > 0)
    small = quat_mul(quat_from_azelcr(torch.tensor(0.01, dtype=torch.float64), 0.0, 0.0), q)
    assert torch.all(quaternion_loss(small, q) > 0)
    # camera loss adds the squared scale / translation error and is sign invariant too
    s, t = torch.rand(64, dtype=torch.float64), torch.rand(64, 2, dtype=torch.float64)
    torch.testing.assert_close(camera_loss(NDCCameras(s, t, q), NDCCameras(s, t, -q)), torch.zeros(64, dtype=torch.float64),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(camera_loss(NDCCameras(s + 0.3, t, q), NDCCameras(s, t, q)),
                               torch.full((64,), 0.09 / 3, dtype=torch.float64))


@pytest.mark.parametrize("size", [128, 64, 256])
def test_encoder_latent_is_256x4x4(size):
    enc = Encoder(size, width=64 if size == 128 else 8).eval()
    with torch.no_grad():
        z = enc(torch.rand(2, 3, size, size))
    assert z.shape == (2, 256, 4, 4)
    assert enc.latent_dim == 4096


def test_encoder_loads_local_weights_and_names_bad_files(tmp_path):
    a, b = Encoder(64, width=8), Encoder(64, width=8)
    path = tmp_path / "resnet.pt"
    torch.save({"module." + k: v for k, v in a.resnet.state_dict().items()}, path)
    c = Encoder(64, width=8, weights=path)
    for k, v in a.resnet.state_dict().items():
        assert torch.equal(c.resnet.state_dict()[k], v)
    assert not torch.equal(b.resnet.conv1.weight, a.resnet.conv1.weight)
    with pytest.raises(ValueError, match="resnet.pt"):
        Encoder(64, width=16, weights=path)  # wrong width
    (tmp_path / "junk.pt").write_text("not torch")
    with pytest.raises(ValueError, match="junk.pt"):
        Encoder(64, width=8, weights=tmp_path / "junk.pt")


def test_mirrored_code_map_is_exact_for_a_mirror_closed_basis():
    g = torch.Generator().manual_seed(1)
    mean = torch.randn(3, 8, 16, generator=g)
    mean = 0.5 * (mean + mean.flip(-1))
    b0 = torch.randn(3, 8, 16, generator=g)
    basis = torch.stack((b0, b0.flip(-1), torch.randn(3, 8, 16, generator=g).abs()))
    basis[2] = 0.5 * (basis[2] + basis[2].flip(-1))
    A, b = mirrored_code_map(mean, basis)
    c = torch.randn(5, 3, generator=g)
    tex = mean + torch.einsum("bm,mchw->bchw", c, basis)
    tex_m = mean + torch.einsum("bm,mchw->bchw", c @ A.T + b, basis)
    torch.testing.assert_close(tex_m, tex.flip(-1), atol=1e-4, rtol=1e-4)


def test_mirror_average_returns_a_mirror_consistent_prediction_and_the_rotation_midpoint():
    from learn.inference import mirror_average
    from learn.networks import Prediction

    g = torch.Generator().manual_seed(2)
    mean = torch.randn(3, 8, 16, generator=g)
    mean = 0.5 * (mean + mean.flip(-1))
    b0 = torch.randn(3, 8, 16, generator=g)
    A, b = mirrored_code_map(mean, torch.stack((b0, b0.flip(-1))))
    B = 5
    q = random_rotation_quats(B, g)
    pred = Prediction(coef=torch.randn(B, 3, generator=g), residual=torch.randn(B, 7, 3, generator=g),
                      tex_code=torch.randn(B, 2, generator=g), tex_residual=torch.randn(B, 3, 8, 16, generator=g),
                      s=torch.rand(B, generator=g) + 0.5, t=torch.randn(B, 2, generator=g), q=q)
    # the exact mirror image's prediction (its quaternion of the opposite sign) averages back to the prediction
    f = pred.cameras.flipped()
    fs, ft, fq = f.s, f.t, f.q
    mirrored = Prediction(coef=pred.coef, residual=pred.residual, tex_code=pred.tex_code @ A.T + b,
                          tex_residual=pred.tex_residual.flip(-1), s=fs, t=ft, q=-fq)
    avg = mirror_average(pred, mirrored, (A, b))
    for f in ("coef", "residual", "tex_code", "tex_residual", "s", "t"):
        torch.testing.assert_close(getattr(avg, f), getattr(pred, f), atol=1e-5, rtol=1e-5)
    assert float(rotation_error_deg(avg.q, pred.q).max()) < 1e-2
    # a disagreeing mirror estimate: the rotation lands halfway between the two estimates
    q2 = random_rotation_quats(B, g)
    fq2 = NDCCameras(pred.s, pred.t, q2).flipped().q
    avg = mirror_average(pred, dataclasses.replace(mirrored, q=fq2), (A, b))
    half = 0.5 * rotation_error_deg(pred.q, q2)
    torch.testing.assert_close(rotation_error_deg(avg.q, pred.q), half, atol=1e-2, rtol=1e-4)
    torch.testing.assert_close(rotation_error_deg(avg.q, q2), half, atol=1e-2, rtol=1e-4)


# ----------------------------------------------------------------------------------------------------------------
# Augmentation keeps the target camera exact
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mirror,rotate", [(0.0, 0.0), (1.0, 0.0), (1.0, 25.0), (0.0, 25.0)])
def test_augmented_target_camera_projects_the_mesh_onto_the_augmented_mask(toy, mirror, rotate):
    col = load_collection(toy["coll"])
    ids = toy["ids"][:4]
    S = 64
    aug = Augmentation(scale=0.15, jitter=0.08, mirror=mirror, rotate=rotate)
    bank = CropBank(col, ids, S, padding=0.05, margin=2 * aug.reach - 1)
    b = bank.sample(torch.arange(len(ids)), aug, torch.Generator().manual_seed(5))
    assert bool(b.mirrored.all()) == (mirror == 1.0) and bool(b.mirrored.any()) == (mirror == 1.0)
    assert (b.angles.abs() > math.radians(1)).any() == (rotate > 0)
    cams = target_cameras([toy["cams"][i] for i in ids], b.windows, b.mirrored, b.angles, dtype=torch.float64)
    faces = torch.as_tensor(toy["tmpl"].faces)
    for k, i in enumerate(ids):
        v = torch.as_tensor(toy["verts"][i], dtype=torch.float64)[None]
        # the framing really moved: the window differs from the nominal crop
        assert abs(b.windows[k].side / bank.nominal[k].side - 1) > 1e-3 or abs(b.windows[k].x0 - bank.nominal[k].x0) > 1e-3
        alpha = soft_rasterize(cams[k:k + 1].project(v).float(), faces, S, sigma=1e-6).alpha[0]
        mask = b.masks[k].numpy()
        assert _hard_iou(alpha.numpy(), mask) > 0.95, i
        if mirror:
            # the unreflected camera does not explain the mirrored crop (the test can fail)
            wrong = soft_rasterize(cams[k:k + 1].flipped().project(v).float(), faces, S, sigma=1e-6).alpha[0]
            assert _hard_iou(wrong.numpy(), mask) < 0.9
        if rotate and abs(float(b.angles[k])) > math.radians(8):
            # ... nor does the camera without the in-plane rotation
            unrolled = target_cameras([toy["cams"][i]], [b.windows[k]], b.mirrored[k:k + 1], None, torch.float64)
            wrong = soft_rasterize(unrolled.project(v).float(), faces, S, sigma=1e-6).alpha[0]
            assert _hard_iou(wrong.numpy(), mask) < 0.93


def test_unaugmented_samples_are_the_nominal_crops(toy):
    from fitter.inputs.preprocess import prepare
    col = load_collection(toy["coll"])
    ids = toy["ids"][:3]
    bank = CropBank(col, ids, 64, padding=0.05)
    b = bank.sample(torch.arange(3), NO_AUGMENTATION)
    ref, _ = prepare(col, ids, size=64, padding=0.05, progress=False)
    assert not bool(b.mirrored.any())
    assert (b.masks - ref.masks).abs().mean() < 0.02
    assert (b.images - ref.images).abs().mean() < 0.02
    for w, c in zip(b.windows, ref.crops):
        assert math.isclose(w.side, c.side) and math.isclose(w.x0, c.x0) and math.isclose(w.y0, c.y0)


@pytest.mark.parametrize("mirror", [0.0, 1.0])
def test_novel_view_camera_projects_the_mesh_onto_the_view_and_frames_it_like_a_crop(toy, mirror):
    from fitter.inputs.preprocess import mask_bbox

    dec = _decoder(toy["model"], toy["tmpl"])
    inst = toy["state"].instances
    q_fit = torch.as_tensor(np.stack([toy["cams"][i].quaternion for i in toy["train"]]), dtype=torch.float32)
    S, pad = 64, 0.05
    settings = NovelViewSettings(2, S, pad, NO_AUGMENTATION, turn_deg=40.0, tilt_deg=15.0)
    views = render_novel_views(dec, inst.coef, inst.residual, inst.tex_code, q_fit, settings,
                               generator=torch.Generator().manual_seed(0))
    assert len(views) == 2 * len(toy["train"])
    b, cams = views.sample(torch.arange(len(views)), mirror, torch.Generator().manual_seed(1))
    assert bool(b.mirrored.all()) == (mirror == 1.0)
    # the views are new viewpoints: none is a fitted camera of its own instance
    assert float(rotation_error_deg(views.cameras.q, q_fit[views.rows]).min()) > 1.0
    faces = torch.as_tensor(toy["tmpl"].faces)
    V = dec.full_verts(inst.coef, inst.residual)
    for k in range(len(views)):
        r = int(b.rows[k])
        alpha = soft_rasterize(cams[k:k + 1].project(V[r:r + 1]), faces, S, sigma=1e-6).alpha[0]
        mask = b.masks[k].numpy()
        assert _hard_iou(alpha.numpy(), mask) > 0.93, k
        # framed as square_crop frames a mask: the box's longer side spans S / (1 + 2 pad), centred
        x1, y1, x2, y2 = mask_bbox(mask)
        assert max(x2 - x1, y2 - y1) == pytest.approx(S / (1 + 2 * pad), abs=2.0)
        assert 0.5 * (x1 + x2) == pytest.approx(S / 2, abs=1.5) and 0.5 * (y1 + y2) == pytest.approx(S / 2, abs=1.5)
        if mirror:  # the unreflected camera does not explain the mirrored view
            wrong = soft_rasterize(cams[k:k + 1].flipped().project(V[r:r + 1]), faces, S, sigma=1e-6).alpha[0]
            assert _hard_iou(wrong.numpy(), mask) < 0.9
    # on white, like a masked photo crop
    assert float(b.images[:, :, :2, :2].min()) > 0.99


def test_photo_textures_reproduce_the_photo_and_complete_the_unseen_side_by_symmetry(toy):
    from deformable.uv import sample_face_textures
    from learn.novel_views import mirror_texel_map, photo_face_textures

    dec = _decoder(toy["model"], toy["tmpl"])
    inst = toy["state"].instances
    col = load_collection(toy["coll"])
    S = 128
    bank = CropBank(col, toy["train"], S, 0.05, margin=0.0)
    cams = target_cameras([toy["cams"][i] for i in toy["train"]], bank.nominal, torch.zeros(len(bank), dtype=torch.bool))
    V = dec.full_verts(inst.coef, inst.residual)
    true_ft = sample_face_textures(dec.textures(inst.tex_code), dec.texel_uv)
    grey = torch.full_like(true_ft, 0.5)
    faces = dec.faces
    mirror = mirror_texel_map(torch.as_tensor(toy["tmpl"].verts), faces, 4)
    # the map is an involution that mirrors texel points
    assert bool((mirror[mirror] == torch.arange(len(mirror))).float().mean() > 0.99)
    ft = photo_face_textures(V, faces, 4, cams, bank.images.float() / 255, bank.masks.float() / 255, grey, mirror)
    assert ft.shape == true_ft.shape
    sharp = dec.settings(S, sigma=1e-6, cull_backfaces=False)

    def err(tex, cameras):
        alpha, rgb = dec.render(V, None, cameras, sharp, face_textures=tex)
        _, ref = dec.render(V, None, cameras, sharp, face_textures=true_ft)
        inner = (alpha > 0.99)[..., None].expand_as(rgb)
        return float((rgb - ref).abs()[inner].mean())

    # seen from its own camera, the photo-painted instance is the photo (the toy's photos are exact renders)
    near, near_grey = err(ft, cams), err(grey, cams)
    assert near < 0.03 and near < 0.2 * near_grey, (near, near_grey)
    # under the flip camera (docs/conventions.md#reflection) the instance shows the side the photo did not: its
    # texels take the colours of their mirror texels, which is the truth for a symmetric texture, where the fallback is not
    far, far_grey = err(ft, cams.flipped()), err(grey, cams.flipped())
    assert far < 0.03 and far < 0.2 * far_grey, (far, far_grey)


def _objective_on_views(toy, dec, views, S, samples=None):
    """The training objective's per-sample terms on unmirrored views, for an untrained tiny network: (targets,
    its predictions, the terms)."""
    from learn.networks import AmortizedNet, NetConfig
    from learn.train import TrainConfig, _Objective, load_targets

    model, targets = load_targets(toy["run"])
    objective = _Objective(TrainConfig(render_size=0), dec, targets, "cpu", samples)
    batch, cams = views.sample(torch.arange(len(views)), 0.0)
    net = AmortizedNet(NetConfig(n_modes=2, n_free=int(model.mean.shape[0]), n_tex_modes=2, uv_size=(16, 32),
                                 size=S, width=8)).eval()
    with torch.no_grad():
        pred = net(batch.images)
    _, terms = objective(net, batch, cams)
    return targets, pred, terms


def test_texture_swapped_views_show_the_donor_texture_and_train_f_towards_the_donor_code(toy):
    from deformable.uv import sample_face_textures

    dec = _decoder(toy["model"], toy["tmpl"])
    inst = toy["state"].instances
    q_fit = torch.as_tensor(np.stack([toy["cams"][i].quaternion for i in toy["train"]]), dtype=torch.float32)
    S = 32
    views = render_novel_views(dec, inst.coef, inst.residual, inst.tex_code, q_fit,
                               NovelViewSettings(3, S, 0.05, NO_AUGMENTATION, texture_swap=1.0),
                               generator=torch.Generator().manual_seed(0))
    swapped = views.tex_rows != views.rows
    assert int(swapped.sum()) >= len(views) // 2
    V = dec.full_verts(inst.coef[views.rows], inst.residual[views.rows])
    errs = {}
    for name, rows in (("donor", views.tex_rows), ("own", views.rows)):
        ft = sample_face_textures(dec.textures(inst.tex_code[rows]), dec.texel_uv)
        alpha, rgb = dec.render(V, None, views.cameras, dec.settings(2 * S, 0.25 * (1.0 / S) ** 2, False),
                                face_textures=ft)
        img = rgb * alpha[..., None] + (1.0 - alpha[..., None])
        img = torch.nn.functional.avg_pool2d(img.permute(0, 3, 1, 2), 2)
        errs[name] = (img - views.images.float() / 255).abs().mean(dim=(1, 2, 3))
    assert float(errs["donor"].max()) < 0.01
    assert float(errs["own"][swapped].min()) > float(errs["donor"][swapped].max())
    # f's texture target is the donor's code, its shape target the shown instance's
    targets, pred, terms = _objective_on_views(toy, dec, views, S)
    code_t = targets.instances.tex_code[views.tex_rows]
    assert torch.allclose(terms["code"], ((pred.tex_code - code_t) ** 2).mean(-1), atol=1e-5)


def test_model_samples_have_the_fitted_coefficients_mean_and_covariance():
    from learn.novel_views import sample_model_shapes

    g = torch.Generator().manual_seed(0)
    coef = torch.randn(12, 3, generator=g, dtype=torch.float64) @ torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.3, 0.0],
                                                                                 [0.0, 0.2, 0.1]], dtype=torch.float64)
    coef = coef + torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    drawn, donors = sample_model_shapes(coef, 40000, torch.Generator().manual_seed(1))
    assert drawn.shape == (40000, 3) and drawn.dtype == coef.dtype
    assert int(donors.min()) >= 0 and int(donors.max()) == 11
    torch.testing.assert_close(drawn.mean(0), coef.mean(0), atol=0.02, rtol=0)
    torch.testing.assert_close(torch.cov(drawn.T), torch.cov(coef.T), atol=0.02, rtol=0.05)
    with pytest.raises(ValueError, match="at least 2"):
        sample_model_shapes(coef[:1], 3)


def test_model_sample_views_show_the_drawn_shape_and_train_f_towards_it(toy):
    from learn.novel_views import join_views, sample_model_shapes

    dec = _decoder(toy["model"], toy["tmpl"])
    inst = toy["state"].instances
    N = inst.coef.shape[0]
    q_fit = torch.as_tensor(np.stack([toy["cams"][i].quaternion for i in toy["train"]]), dtype=torch.float32)
    S = 32
    gen = torch.Generator().manual_seed(0)
    coef_k, donors = sample_model_shapes(inst.coef, 3, gen)
    residual_k = inst.residual[donors]
    fitted = render_novel_views(dec, inst.coef, inst.residual, inst.tex_code, q_fit,
                                NovelViewSettings(1, S, 0.05, NO_AUGMENTATION), generator=gen)
    sampled = render_novel_views(dec, coef_k, residual_k, inst.tex_code, q_fit,
                                 NovelViewSettings(2, S, 0.05, NO_AUGMENTATION), generator=gen, texture_rows=donors)
    views = join_views([fitted, sampled], [0, N])
    assert len(views) == N + 6
    assert views.rows[N:].tolist() == [N, N, N + 1, N + 1, N + 2, N + 2]
    assert views.tex_rows[N:].tolist() == donors.repeat_interleave(2).tolist()
    # a sampled view is the drawn shape under its camera: its silhouette, re-rendered, matches
    V = dec.full_verts(coef_k, residual_k).repeat_interleave(2, dim=0)
    alpha, _ = dec.render(V, None, views.cameras[N:], dec.settings(2 * S, 0.25 * (1.0 / S) ** 2, False))
    alpha = torch.nn.functional.avg_pool2d(alpha[:, None], 2)[:, 0]
    assert float((alpha - views.masks[N:].float() / 255).abs().max()) < 0.02
    # f's shape targets for those views are the drawn coefficients, its texture targets the donors' codes
    targets, pred, terms = _objective_on_views(toy, dec, views, S, (coef_k, residual_k))
    coef_t = torch.cat((targets.instances.coef, coef_k))[views.rows]
    code_t = targets.instances.tex_code[views.tex_rows]
    torch.testing.assert_close(terms["coef"], ((pred.coef - coef_t) ** 2).mean(-1), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(terms["code"], ((pred.tex_code - code_t) ** 2).mean(-1), atol=1e-5, rtol=1e-4)


# ----------------------------------------------------------------------------------------------------------------
# Glue to the fitter
# ----------------------------------------------------------------------------------------------------------------
def test_fit_state_from_cameras_round_trips_pixel_cameras(toy):
    from fitter.results.outputs import pixel_cameras
    from learn.warmstart import hypotheses_around

    cams = pixel_cameras(toy["state"], toy["fitter"].data.crops)
    for i, c in zip(toy["train"], cams):
        ref = toy["cams"][i]
        assert np.allclose(c[0].R, ref.R, atol=1e-5) and math.isclose(c[0].s, ref.s, rel_tol=1e-5)
        assert np.allclose(c[0].t, ref.t, atol=1e-3)
    # hypotheses: the prediction first, then its depth-reversed twin (same silhouette), then turned views
    i = toy["train"][0]
    hyp = hypotheses_around(toy["cams"][i], 4, spread=45.0)
    assert len(hyp) == 4 and np.allclose(hyp[0].R, toy["cams"][i].R)
    a0, _ = _render_pixel(toy["verts"][i], toy["tmpl"].faces, hyp[0], (H_IMG, W_IMG))
    a1, _ = _render_pixel(toy["verts"][i], toy["tmpl"].faces, hyp[1], (H_IMG, W_IMG))
    assert _hard_iou(a0, a1) > 0.97
    q = torch.as_tensor(np.stack([h.quaternion for h in hyp]))
    assert float(rotation_error_deg(q[2], q[0])) == pytest.approx(45.0, abs=1e-6)
    assert float(rotation_error_deg(q[3], q[0])) == pytest.approx(45.0, abs=1e-6)
    assert float(rotation_error_deg(q[1], q[0])) > 1.0


def test_fit_state_from_cameras_gives_test_time_fitting_the_fits_proportions(toy):
    """A fit with ``proportions`` refines each new instance's too: from 1 (f predicts none; its residual carries
    them) or from the ones given; a fit without them has none, given or not."""
    from learn.warmstart import fit_state_from_cameras

    fitter, model = toy["fitter"], toy["model"]
    cams = [[toy["cams"][i]] for i in toy["train"]]
    n, cfg = len(cams), fitter.cfg
    try:
        fitter.cfg = dataclasses.replace(cfg, proportions=False)
        assert fit_state_from_cameras(fitter, model, cams).instances.stretch is None
        fitter.cfg = dataclasses.replace(cfg, proportions=True)
        st = fit_state_from_cameras(fitter, model, cams).instances.stretch
        assert st is not None and st.shape == (n, 3) and not st.any()
        given = InstanceState.zeros(n, model, proportions=True)
        given.stretch[:] = torch.randn(n, 3, generator=torch.Generator().manual_seed(0))
        st = fit_state_from_cameras(fitter, model, cams, given).instances.stretch
        torch.testing.assert_close(st, given.stretch.to(st.dtype))
        wrong = dataclasses.replace(given, stretch=given.stretch[:, :2])
        with pytest.raises(ValueError, match=r"proportions \(%d, 2\)" % n):
            fit_state_from_cameras(fitter, model, cams, wrong)
        fitter.cfg = dataclasses.replace(cfg, proportions=False)
        assert fit_state_from_cameras(fitter, model, cams, given).instances.stretch is None
    finally:
        fitter.cfg = cfg


def test_refinement_multiplex_holds_the_prediction_its_twin_and_grid_cells(toy):
    """Zero rounds: the multiplex is exactly what refinement starts from."""
    from learn.warmstart import Refinement, refine_instances

    fitter = toy["fitter"]
    cfg = dataclasses.replace(fitter.cfg, init_steps=(2, 1), grid=(4, 2))
    cams = [toy["cams"][i] for i in toy["train"]]
    inst = toy["state"].instances
    _, state = refine_instances(toy["tmpl"], toy["model"], fitter.data, cfg, cams, inst,
                                Refinement(rounds=0, hypotheses=4))
    mp = state.multiplex
    assert mp.k == 4
    torch.testing.assert_close(mp.weights, torch.full_like(mp.weights, 0.25))
    ndc = [crop.camera_to_ndc(c) for crop, c in zip(fitter.data.crops, cams)]
    q_pred = torch.as_tensor(np.stack([c[2] for c in ndc]), dtype=mp.q.dtype)
    assert float(rotation_error_deg(mp.q[:, 0], q_pred).max()) < 1e-3          # g's camera first
    assert float(rotation_error_deg(mp.q[:, 1], q_pred).min()) > 1.0           # then its twin
    # the grid cells: distinct from each other (NMS off: top-2 of 8 refined cells) and not copies of g's camera
    assert float(rotation_error_deg(mp.q[:, 2], mp.q[:, 3]).min()) > 1e-3
    with pytest.raises(ValueError, match="at least one"):
        refine_instances(toy["tmpl"], toy["model"], fitter.data, cfg, cams, inst, Refinement(rounds=0, predicted=0))


# ----------------------------------------------------------------------------------------------------------------
# Training, prediction, comparison
# ----------------------------------------------------------------------------------------------------------------
def test_tiny_training_run_loss_falls_and_resumes(toy, trained, tmp_path):
    from learn.train import train_amortized

    cfg, summary = trained
    out = toy["run"] / "amortized"
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert log[-1].get("bn_recalibrated")
    log = [e for e in log if "loss" in e]
    assert len(log) == cfg.epochs
    first, last = np.mean([e["loss"] for e in log[:2]]), np.mean([e["loss"] for e in log[-2:]])
    assert last < 0.6 * first, (first, last)
    assert np.mean([e["cam"] for e in log[-2:]]) < np.mean([e["cam"] for e in log[:2]])
    assert (out / "weights.pt").is_file() and (out / "checkpoint.pt").is_file()
    # resume continues the same run; other settings are refused
    import dataclasses
    short = dataclasses.replace(cfg, epochs=2)
    train_amortized(toy["run"], toy["coll"], tmp_path / "a", short, progress=False)
    more = dataclasses.replace(cfg, epochs=3)
    train_amortized(toy["run"], toy["coll"], tmp_path / "a", more, resume=True, progress=False)
    log2 = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    log2 = [e for e in log2 if "loss" in e]
    assert [e["epoch"] for e in log2] == [0, 1, 2]
    with pytest.raises(ValueError, match="other settings"):
        train_amortized(toy["run"], toy["coll"], tmp_path / "a", dataclasses.replace(more, lr=1.0, epochs=4),
                        resume=True, progress=False)


def test_training_on_novel_views_lowers_their_rotation_error(toy, trained, tmp_path):
    from learn.train import train_amortized

    cfg, _ = trained
    # views near the fitted ones: a training this short cannot learn the default's wider spread of elevations
    cfg = dataclasses.replace(cfg, novel_views=4, novel_batch=6, render_size=0, novel_tilt_deg=10.0)
    train_amortized(toy["run"], toy["coll"], tmp_path / "nv", cfg, progress=False)
    log = [json.loads(x) for x in (tmp_path / "nv" / "log.jsonl").read_text().splitlines()]
    log = [e for e in log if "loss" in e]
    first, last = np.mean([e["rot_err_novel"] for e in log[:2]]), np.mean([e["rot_err_novel"] for e in log[-2:]])
    assert last < 0.8 * first, (first, last)


def test_batchnorm_recalibration_averages_over_the_training_mix_of_photos_and_views(toy):
    from learn.networks import AmortizedNet, NetConfig
    from learn.train import recalibrate_batchnorm

    col = load_collection(toy["coll"])
    aug = Augmentation(scale=0.05, jitter=0.03)
    bank = CropBank(col, toy["train"], 64, padding=0.05, margin=0.35)
    inst = toy["state"].instances
    q_fit = torch.as_tensor(np.stack([toy["cams"][i].quaternion for i in toy["train"]]), dtype=torch.float32)
    views = render_novel_views(_decoder(toy["model"], toy["tmpl"]), inst.coef, inst.residual, inst.tex_code,
                               q_fit, NovelViewSettings(2, 64, 0.05, aug), generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    net = AmortizedNet(NetConfig(n_modes=2, n_free=int(toy["model"].mean.shape[0]), n_tex_modes=2, uv_size=(16, 32),
                                 size=64, width=8))
    bn = next(m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    seen = []
    hook = bn.register_forward_hook(lambda m, x, y: seen.append(x[0].detach()))
    recalibrate_batchnorm(net, bank, aug, 0.8, "cpu", passes=2, batch=4, novel=views, views_per_photo=0.5)
    hook.remove()
    # every batch held its photos and half as many views
    assert sorted({x.shape[0] for x in seen}) == [3, 6]   # 6 photos in batches of 4 -> (4 + 2), (2 + 1)
    # the statistics are the exact average of the batches' means (the photo-only statistics are not)
    mean = torch.stack([x.mean(dim=(0, 2, 3)) for x in seen]).mean(0)
    torch.testing.assert_close(bn.running_mean, mean, atol=1e-5, rtol=1e-4)
    photos_only = torch.stack([x[: (4 if x.shape[0] == 6 else 2)].mean(dim=(0, 2, 3)) for x in seen]).mean(0)
    assert float((bn.running_mean - photos_only).abs().max()) > 1e-3


def test_predict_writes_a_loadable_mesh(toy, trained, tmp_path):
    from learn.inference import predict_file

    i = toy["test"][0]
    res = predict_file(toy["coll"] / "images" / f"{i}.png", toy["run"], toy["coll"] / "masks" / f"{i}.png",
                       tmp_path / "p")
    v, f = load_mesh(tmp_path / "p" / "mesh.obj")
    assert v.shape == toy["tmpl"].verts.shape and f.shape == toy["tmpl"].faces.shape
    assert np.all(np.isfinite(v)) and np.ptp(v, axis=0).max() > 0.5
    for name in ("mesh.png", "predicted_view.png", "overlay.png", "novel_90.png", "novel_180.png", "silhouette.png"):
        assert (tmp_path / "p" / name).is_file(), name
    cam = PixelCamera.from_json(json.loads((tmp_path / "p" / "camera.json").read_text()))
    assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-5) and res["mask_given"]
    # without a mask the predicted silhouette is the object; refinement runs from the prediction (it is skipped
    # only where that silhouette is empty, which a trained network's is not)
    plain = predict_file(toy["coll"] / "images" / f"{i}.png", toy["run"], None, tmp_path / "q0")
    assert not plain["mask_given"] and plain["refined_steps"] == 0
    assert (cv2.imread(str(tmp_path / "q0" / "silhouette.png"), cv2.IMREAD_GRAYSCALE) > 127).any()
    res2 = predict_file(toy["coll"] / "images" / f"{i}.png", toy["run"], None, tmp_path / "q", refine_steps=2)
    assert not res2["mask_given"] and res2["refined_steps"] == 2
    assert res2["camera"] != plain["camera"]  # the two steps moved the camera
    load_mesh(tmp_path / "q" / "mesh.obj")
    with pytest.raises(ValueError, match="not a fit RUN"):
        predict_file(toy["coll"] / "images" / f"{i}.png", toy["coll"], None, tmp_path / "r")
    with pytest.raises(ValueError, match="no amortised weights"):
        predict_file(toy["coll"] / "images" / f"{i}.png", toy["run"], None, tmp_path / "r", weights=tmp_path / "x.pt")


def test_inference_matches_batch_and_its_timing_keeps_the_thread_count(toy, trained):
    from learn.inference import Predictor

    p = Predictor.load(toy["run"])
    x = torch.rand(3, 3, p.size, p.size)
    a = p.predict_crops(x)
    b = p.predict_crops(x[1:2])
    torch.testing.assert_close(a.q[1:2], b.q, atol=1e-5, rtol=1e-5)  # eval mode: no batch statistics
    # how fast is bench's business; here what time_inference reports and that it restores the thread count
    threads = torch.get_num_threads()
    t = p.time_inference(n=5, threads=threads + 1, decode=False)
    assert torch.get_num_threads() == threads
    assert (t["n"], t["threads"], t["size"], t["decode"]) == (5, threads + 1, p.size, False)
    assert np.isfinite(t["ms_median"]) and t["ms_mean"] >= 0


@pytest.mark.parametrize("codes", ["mean", "predicted"])
def test_refined_method_starts_from_the_mean_or_fs_codes(toy, trained, tmp_path, codes):
    from fitter.results.outputs import load_run_model
    from learn.compare import CompareConfig, compare

    cfg = CompareConfig(methods=("refined",), refine_rounds=0, hypotheses=2, refine_codes=codes, render_size=64)
    compare(toy["coll"], toy["run"], tmp_path / "cmp", cfg, progress=False)
    _, ids, inst = load_run_model(tmp_path / "cmp" / "refined")          # zero rounds: the starting codes
    assert sorted(ids) == sorted(toy["test"])
    start = float(inst.coef.abs().max() + inst.tex_code.abs().max())
    assert (start == 0.0) == (codes == "mean"), start
    with pytest.raises(ValueError, match="refine_codes"):
        compare(toy["coll"], toy["run"], tmp_path / "bad", dataclasses.replace(cfg, refine_codes="f"), progress=False)


@pytest.mark.slow
def test_compare_writes_runs_of_all_three_methods(toy, trained, tmp_path):
    from fitter.results.evaluate import evaluate_run
    from learn.compare import CompareConfig, compare

    cfg = CompareConfig(refine_rounds=1, refine_passes=1, hypotheses=2, render_size=64,
                        optimize_overrides={"rounds": 1, "init_steps": (3, 2), "grid": (4, 2), "restarts": False,
                                            "prune_round": 1})
    res = compare(toy["coll"], toy["run"], tmp_path / "cmp", cfg, progress=False)
    assert set(res["methods"]) == {"amortized", "optimized", "refined"}
    for m, r in res["methods"].items():
        assert (tmp_path / "cmp" / m / "cameras.json").is_file()
        for i in toy["test"]:
            assert (tmp_path / "cmp" / m / "instances" / f"{i}.obj").is_file()
        assert r["n"] == N_TEST and r["rotation_mean"] is not None and r["seconds_per_image"] > 0
        assert r["mask_iou_soft"] is not None and r["shape_error"] is not None
        again = evaluate_run(tmp_path / "cmp" / m, toy["coll"], "test", render_size=64, progress=False)
        assert again["cameras"]["rotation_mean"] == pytest.approx(r["rotation_mean"])
    assert res["methods"]["refined"]["seconds_per_image"] > res["methods"]["amortized"]["seconds_per_image"]
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| amortized |" in md and "| refined |" in md
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 1000


@pytest.mark.parametrize("every", [0.0, float("inf")])
def test_training_killed_mid_run_resumes_to_the_uninterrupted_weights(toy, trained, tmp_path, monkeypatch, every):
    """Checkpoints every epoch (0 s) or only after the last (inf): a kill in epoch 3 of 4 resumes (from epoch 2,
    or afresh) to the same weights as an uninterrupted run."""
    import dataclasses

    import learn.train as T

    cfg = dataclasses.replace(trained[0], epochs=4)
    ref = tmp_path / "ref"
    T.train_amortized(toy["run"], toy["coll"], ref, cfg, progress=False, checkpoint_seconds=every)
    writes = []
    orig_write, orig_lr = T.write_checkpoint, T._lr_at
    monkeypatch.setattr(T, "write_checkpoint", lambda *a, **k: (writes.append(a[1]["epoch"]), orig_write(*a, **k)))

    def lr_or_kill(c, epoch):
        if epoch == 2 and not resumed:
            raise KeyboardInterrupt
        return orig_lr(c, epoch)

    monkeypatch.setattr(T, "_lr_at", lr_or_kill)
    out, resumed = tmp_path / "killed", False
    with pytest.raises(KeyboardInterrupt):
        T.train_amortized(toy["run"], toy["coll"], out, cfg, progress=False, checkpoint_seconds=every)
    assert writes == ([1, 2] if every == 0 else [])
    resumed = True
    T.train_amortized(toy["run"], toy["coll"], out, cfg, resume=True, progress=False, checkpoint_seconds=every)
    assert writes[-2:] == [4, 4] and (every == 0 or writes == [4, 4])     # after epoch 4, then recalibrated
    a = torch.load(ref / "weights.pt", weights_only=False)["state_dict"]
    b = torch.load(out / "weights.pt", weights_only=False)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
