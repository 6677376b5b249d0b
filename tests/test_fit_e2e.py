"""End to end: the collection fitter recovers known cameras of a small synthetic collection, and resumes exactly."""
import json

import numpy as np
import pytest
import torch

from deformable.cameras import NDCCameras, PixelCamera, rotation_error_deg
from fitter.inputs.collection import read_cameras_json
from fitter.config import FitConfig
from fitter.run import fit_collection
from fitter.synthetic import CameraDistribution, SyntheticConfig, make_collection


def small_config(**kw) -> FitConfig:
    cfg = FitConfig(init_sizes=(32,), init_steps=(20,), coarse_size=32, size=48, rounds=5, prune_round=2,
                    passes_per_round=2, restart_every=2, restart_max_evals=30, restart_size=32, n_modes=2,
                    grow_every=2)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    cams = CameraDistribution(width=(120, 150), height=(100, 130))
    make_collection(out, SyntheticConfig(n=20, n_test=0, seed=3, camera=cams, mc_resolution=64), sheet=False)
    return out


def rotation_errors(collection, run) -> np.ndarray:
    gt = read_cameras_json(collection / "cameras.json")
    pred = read_cameras_json(run / "cameras.json")
    ids = sorted(pred)
    qg = torch.tensor(np.stack([gt[i].quaternion for i in ids]))
    qp = torch.tensor(np.stack([pred[i].quaternion for i in ids]))
    return rotation_error_deg(qp, qg).numpy()


@pytest.mark.slow
def test_fitter_recovers_known_cameras(collection, tmp_path):
    run = tmp_path / "run"
    summary = fit_collection(collection, run, small_config(), progress=False, report=False)
    err = rotation_errors(collection, run)
    single = tmp_path / "single"
    fit_collection(collection, single, small_config(grid=(1, 1), prune_to=1, restarts=False), progress=False,
                   report=False, evaluate=False, write_instances=False)
    err_single = rotation_errors(collection, single)
    # The multiplex recovers most viewpoints; one camera per instance (CMR-nokp) does not.
    assert np.median(err) < 20.0, np.sort(err)
    assert np.mean(err < 30.0) > 0.7, np.sort(err)
    assert np.mean(err_single) > 2 * np.mean(err), (np.mean(err_single), np.mean(err))
    m = summary["metrics"]
    assert m["masks"]["soft"] > 0.75
    # At 48 px and 5 rounds the shape is barely learned (the demo benchmark measures that: 0.0120 against the
    # template's 0.0152); here the fit must only not wreck it. Measured: 1.07 x the template's error with the
    # default mini-batches, 1.04 x with one shared step per pass.
    assert m["shape"]["mean"] < m["shape"]["template_mean"] * 1.10
    for name in ("cameras.json", "multiplex.json", "model/mean.obj", "model/model.npz", "log.jsonl",
                 "config.json", "checkpoint.pt"):
        assert (run / name).exists(), name
    assert len(list((run / "instances").glob("*.obj"))) == 20
    # the written textures are baked under the final cameras (fitter.bake), closer to the images than the fit's
    from PIL import Image
    assert Image.open(next((run / "instances").glob("*.png"))).size == tuple(reversed(FitConfig().bake_uv_size))
    assert summary["bake"]["pixel_baked"] < 0.8 * summary["bake"]["pixel_low_rank"], summary["bake"]
    # residuals stay frozen at zero before config.residual_round; the basis carries every deformation
    fitted = np.load(run / "model" / "model.npz")
    assert not np.any(fitted["residual"]) and np.abs(fitted["coef"]).max() > 0
    mp = json.loads((run / "multiplex.json").read_text())
    assert all(abs(sum(h["weight"] for h in hyps) - 1.0) < 1e-4 for hyps in mp.values())


@pytest.mark.slow
@pytest.mark.parametrize("hypothesis_codes,proportions,side_check,mask_balance,focal",
                         [(False, False, (), 0.0, None), (True, False, (), 0.0, None), (False, True, (), 0.0, None),
                          (False, False, (0.8,), 0.1, None), (False, False, (0.8,), 0.0, 150.0)])
def test_resume_gives_the_uninterrupted_result(collection, tmp_path, hypothesis_codes, proportions, side_check,
                                               mask_balance, focal):
    # the proportions' row also fits asymmetric poses (both per-instance shape unknowns outside the basis codes)
    # the side check 0.8 falls on round 2 of 3, after the cut, and on none of the 2 rounds the "killed" run has;
    # with mask_balance it weighs the mask by the weight of that round, which comes from the checkpoint's history;
    # with a focal length the cameras' inv_focal goes through the checkpoint
    cfg = dict(rounds=3, prune_round=1, restart_every=1, hypothesis_codes=hypothesis_codes, proportions=proportions,
               asymmetry=proportions, asymmetry_round=1, side_checks=side_check, mask_balance=mask_balance, focal=focal)
    full = tmp_path / "full"
    fit_collection(collection, full, small_config(**cfg), progress=False, report=False, evaluate=False,
                   write_instances=False)
    part = tmp_path / "part"
    fit_collection(collection, part, small_config(**dict(cfg, rounds=2)), progress=False, report=False,
                   evaluate=False, write_instances=False)          # "killed" after round 2
    fit_collection(collection, part, small_config(**cfg), resume=True, progress=False, report=False,
                   evaluate=False, write_instances=False)
    a = json.loads((full / "multiplex.json").read_text())
    b = json.loads((part / "multiplex.json").read_text())
    for i in a:
        for ha, hb in zip(a[i], b[i]):
            assert np.allclose(ha["R"], hb["R"], atol=1e-6) and abs(ha["weight"] - hb["weight"]) < 1e-6
    if focal is not None:
        assert all(h["focal"] == focal for hs in b.values() for h in hs)
    if mask_balance:    # each round from the second weighs the mask by the previous round's losses, below w_mask
        from fitter.losses import balanced_mask_weight

        log = [json.loads(line) for line in (part / "log.jsonl").read_text().splitlines()]
        rounds = [e for e in log if e.get("round", -1) >= 0]
        assert [e["w_mask"] for e in rounds][0] == FitConfig().w_mask
        for prev, e in zip(rounds, rounds[1:]):
            assert e["w_mask"] == pytest.approx(balanced_mask_weight(prev["mask"], prev["pixel"], mask_balance,
                                                                     FitConfig().w_mask), rel=1e-5)
            assert e["w_mask"] < FitConfig().w_mask
    if hypothesis_codes:    # each hypothesis's own codes went through the checkpoint; the instance's are the best's
        from fitter.checkpoint import read_checkpoint
        ckpt, _ = read_checkpoint(part / "checkpoint.pt", "fit")
        coef, best = ckpt["multiplex"]["coef"], ckpt["multiplex"]["weights"].argmax(1)
        assert torch.equal(ckpt["instances"]["coef"], coef[torch.arange(len(best)), best])
        assert (coef[:, :, None] - coef[:, None]).abs().amax(-1).amax((1, 2)).min() > 0
    if proportions:     # the proportions went through the checkpoint into model.npz; f's targets carry them
        from fitter.checkpoint import read_checkpoint
        from fitter.model import state_shapes, state_verts
        from fitter.results.outputs import load_run_model, load_run_template
        from learn.data import load_targets

        full_ckpt, _ = read_checkpoint(full / "checkpoint.pt", "fit")
        part_ckpt, _ = read_checkpoint(part / "checkpoint.pt", "fit")
        stretch = part_ckpt["instances"]["stretch"]
        assert torch.allclose(stretch, full_ckpt["instances"]["stretch"], atol=1e-6)
        assert (stretch - stretch.mean(1, keepdim=True)).abs().max() > 1e-3
        model, _, inst = load_run_model(part)
        assert torch.allclose(inst.stretch, stretch)
        model, targets = load_targets(part)
        assert targets.instances.stretch is None
        assert torch.allclose(state_shapes(model, targets.instances), state_shapes(model, inst), atol=1e-5)
        # the asymmetric poses, learned from round 1, went through the checkpoint into model.npz, and the shapes
        # read back from it are asymmetric
        asym = part_ckpt["instances"]["asym"]
        assert torch.allclose(asym, full_ckpt["instances"]["asym"], atol=1e-6) and asym.abs().max() > 1e-4
        assert torch.allclose(inst.asym, asym[:, :model.n_active])
        sym = load_run_template(part).symmetry
        assert sym.max_asymmetry(state_verts(model, inst, sym)[0]) > 1e-5


def test_shared_model_steps_once_per_mini_batch(collection, tmp_path):
    """20 instances, K = 12 before pruning, 60 renders a batch: 5 instances, so 4 shared steps per pass."""
    run = tmp_path / "run"
    cfg = small_config(rounds=1, passes_per_round=2, batch_renders=60, restarts=False, init_steps=(2,))
    fit_collection(collection, run, cfg, progress=False, report=False, evaluate=False, write_instances=False)
    from fitter.checkpoint import read_checkpoint
    ckpt, _ = read_checkpoint(run / "checkpoint.pt", "fit")
    steps = {int(s["step"]) for s in ckpt["optim"]["shared"]["state"].values()}
    assert steps == {2 * 4}, steps


def test_restarts_move_collapsed_hypotheses_and_the_local_stage_lowers_their_loss(collection):
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.optimize import CollectionFitter
    from fitter.inputs.preprocess import prepare
    from fitter.restarts import restart_hypotheses

    col = load_collection(collection)
    cfg = small_config(grid=(4, 2), restart_max_evals=20, restart_max_per_check=4)
    data, _ = prepare(col, col.subset("all")[:6], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    losses = {}
    for steps in (0, 10):
        cfg.restart_polish_steps = steps
        state = fitter.initial_state()
        mp = state.multiplex
        mp.q[:, 1] = mp.q[:, 0]                               # hypothesis 1 collapses onto hypothesis 0 ...
        mp.mask_loss[:, 0], mp.mask_loss[:, 1] = 0.1, 0.2     # ... which is better
        mp.mask_loss[:, 2:] = 0.15
        before = mp.q.clone()
        events = restart_hypotheses(state, fitter.at_size(32), cfg, fitter.faces, fitter.texel_uv, fitter.sym, seed=0)
        assert len(events) == 4 and all(e["reason"] == "collapsed" and e["accepted"] for e in events)
        for e in events:
            n, k = e["instance"], e["hypothesis"]
            assert k == 1 and float(rotation_error_deg(mp.q[n, k], before[n, k])) > 1.0
        losses[steps] = np.mean([e["loss_after"] for e in events])
    assert losses[10] < losses[0], losses


@pytest.mark.parametrize("pixel_round", [0, 5])
def test_softmin_weights_take_the_pixel_loss_from_pixel_weights_round_on(collection, tmp_path, pixel_round):
    """Before ``pixel_weights_round`` the weights are the mask loss's softmin alone; from it on both losses'."""
    from fitter.checkpoint import read_checkpoint
    from fitter.multiplex import softmin_weights

    run = tmp_path / "run"
    cfg = small_config(rounds=1, passes_per_round=1, restarts=False, init_steps=(2,), pixel_weights_round=pixel_round)
    fit_collection(collection, run, cfg, progress=False, report=False, evaluate=False, write_instances=False)
    mp = read_checkpoint(run / "checkpoint.pt", "fit")[0]["multiplex"]
    mask_only = softmin_weights(mp["mask_loss"], None, cfg.softmin_peakiness)
    both = softmin_weights(mp["mask_loss"], mp["pixel_loss"], cfg.softmin_peakiness)
    assert not torch.allclose(mask_only, both, atol=1e-3)  # the pixel loss does change the weights here
    assert torch.allclose(mp["weights"], mask_only if pixel_round > 0 else both, atol=1e-6)


@pytest.mark.parametrize("codes", ["shape", "tex"])
def test_instance_codes_stay_at_zero_before_their_round(collection, codes):
    """``shape_code_round`` / ``tex_code_round``: every instance keeps the mean shape (texture) before the round,
    and its codes move from it on, while the other codes move from the start."""
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.optimize import CollectionFitter
    from fitter.inputs.preprocess import prepare

    col = load_collection(collection)
    cfg = small_config(rounds=2, prune_round=2, passes_per_round=1, restarts=False, init_steps=(2,),
                       **{f"{codes}_code_round": 1})
    data, _ = prepare(col, col.subset("all")[:6], size=48, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    norms = []

    def on_round(state):
        inst = state.instances
        norms.append((float(inst.coef.abs().max()), float(inst.tex_code.abs().max())))

    fitter.fit(on_round=on_round)
    held, free = (0, 1) if codes == "shape" else (1, 0)
    assert [n[held] for n in norms[:2]] == [0.0, 0.0], norms     # the initialisation and round 0
    assert norms[2][held] > 0.0 and norms[1][free] > 0.0, norms


@pytest.mark.parametrize("category", [False, True])
def test_hypotheses_are_weighed_by_the_category_texture_when_asked(collection, category):
    """``category_texture_weights``: the pixel loss in the softmin renders the mean texture (codes zero)."""
    from deformable.shading import Lighting
    from deformable.template import load_template
    from deformable.uv import sample_face_textures
    from fitter.inputs.collection import load_collection
    from fitter.model import instance_textures
    from fitter.multiplex import softmin_weights
    from fitter.optimize import CollectionFitter
    from fitter.inputs.preprocess import prepare

    col = load_collection(collection)
    cfg = small_config(grid=(4, 2), category_texture_weights=category, freeze_shared=True, flip_texture=False)
    data, _ = prepare(col, col.subset("all")[:6], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    inst = state.instances
    inst.tex_code.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(0))  # codes far from the mean texture
    cam, io, shared = (fitter._camera_optimisers(state.multiplex.k, 0.0), fitter._instance_optimisers(state),
                       fitter._shared_optimiser(state.model))
    for o in (*cam.values(), *io.values()):
        o.lr = 0.0                                        # the pass then leaves the state as it found it
    fitter._pass(state, 32, False, 0, cam, io, shared)
    mp, model, n = state.multiplex, state.model, fitter.n
    rows = torch.arange(n)
    verts = fitter.full_verts(model.mean.detach())[None, None].expand(n, mp.k, -1, -1)
    code = torch.zeros_like(inst.tex_code) if category else inst.tex_code
    with torch.no_grad():
        ft = sample_face_textures(instance_textures(model.tex_mean, model.tex_basis, code, None), fitter.texel_uv)
        lighting = Lighting(mp.light, fitter.normals.texel_normals(verts[:, 0])) if cfg.shading else None
        _, lp, _ = fitter._hypothesis_losses(verts, mp.cameras, ft[:, None].expand(n, mp.k, -1, -1, -1),
                                             fitter.at_size(32), rows, 32, False, lighting)
    torch.testing.assert_close(mp.pixel_loss, lp, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(mp.weights, softmin_weights(mp.mask_loss, lp, cfg.softmin_peakiness), atol=1e-5,
                               rtol=1e-4)


def test_the_initialisation_renders_a_coarser_level_where_faces_are_sub_pixel():
    """init_level_of_detail: level 2 (320 faces) at 32 px for a level-3 template, the full mesh at 64 px; its
    outlines match the full mesh's."""
    import dataclasses

    from deformable.template import icosphere, load_template
    from deformable.io import save_obj
    from fitter.losses import soft_iou
    from deformable.cameras import NDCCameras
    from deformable.rasterizer import RenderSettings
    from fitter.multiplex import render_hypotheses
    from fitter.optimize import CollectionFitter

    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        v, f = icosphere(2)
        save_obj(Path(tmp) / "t.obj", v * np.array([0.6, 1.5, 0.8]), f)
        tmpl = load_template(Path(tmp) / "t.obj", homogenise="always", subdivisions=3)
    cfg = dataclasses.replace(small_config(), init_level_of_detail=True)
    fitter = CollectionFitter.__new__(CollectionFitter)      # only the mesh helpers are used
    fitter.cfg, fitter.template, fitter.device = cfg, tmpl, torch.device("cpu")
    fitter.faces = torch.as_tensor(tmpl.faces)
    fitter._init_faces = {}
    assert fitter.init_faces(32).shape[0] == 320 and fitter.init_faces(64) is fitter.faces
    fitter.cfg = dataclasses.replace(cfg, init_level_of_detail=False)
    assert fitter.init_faces(32) is fitter.faces
    verts = torch.as_tensor(tmpl.verts, dtype=torch.float32)[None].expand(8, -1, -1)
    q = torch.nn.functional.normalize(torch.randn(8, 1, 4, generator=torch.Generator().manual_seed(0)), dim=-1)
    cams = NDCCameras(torch.full((8, 1), 0.7), torch.zeros(8, 1, 2), q)
    # front faces only, as when this test was written (render_hypotheses culled by default then): a closed
    # mesh's outline, which is what the two levels must share
    settings = RenderSettings(32, cfg.sigma * 16, cfg.gamma, cull_backfaces=True)
    full, _ = render_hypotheses(verts, fitter.faces, cams, settings)
    coarse, _ = render_hypotheses(verts, torch.as_tensor(fitter._init_faces[2]), cams, settings)
    # the same outline; the soft edge is a little thinner (fewer faces add up in SoftRas's aggregate)
    assert float(soft_iou((coarse[:, 0] > 0.5).float(), (full[:, 0] > 0.5).float()).min()) > 0.93
    assert float((coarse - full).abs().mean()) < 0.05


@pytest.mark.parametrize("shading", [False, True])
def test_each_hypothesis_refines_its_own_light_when_shading(collection, shading):
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config(grid=(4, 2), shading=shading, flip_texture=False)
    data, _ = prepare(col, col.subset("all")[:6], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    cam, io, shared = (fitter._camera_optimisers(state.multiplex.k, cfg.lr_cam_rot), fitter._instance_optimisers(state),
                       fitter._shared_optimiser(state.model))
    fitter._pass(state, 32, False, 0, cam, io, shared)
    light = state.multiplex.light
    if not shading:
        assert light.abs().max() == 0
        return
    # every light took Adam steps of about lr_light from zero, each on its own hypothesis's loss
    assert light.abs().amax(-1).min() > 0.5 * cfg.lr_light
    assert (light[:, :, None] - light[:, None]).abs().amax(-1).amax((1, 2)).min() > 1e-3


@pytest.mark.parametrize("shading,free_texture,proportions", [(False, False, False), (True, False, False),
                                                              (True, True, False), (True, False, True)])
def test_own_codes_equal_to_the_instances_give_the_shared_objective_and_its_gradient_split(collection, shading,
                                                                                           free_texture, proportions):
    """With every hypothesis holding its instance's codes, ``hypothesis_codes`` changes no render: the losses, the
    cameras', lights' and shared model's gradients are the shared codes' objective's, and the softmin-weighted
    sum of the hypotheses' own code gradients is the instance codes' gradient (each hypothesis's is its own
    loss's). Only the total differs: every hypothesis pays its own shape's priors. The free_texture ablation's UV
    images stay the instance's and take the same gradient either way, and so do the instance's proportions."""
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config(grid=(4, 2), shading=shading, n_modes=3, initial_modes=3, free_texture=free_texture,
                       proportions=proportions)
    data, _ = prepare(col, col.subset("all")[:4], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    g = torch.Generator().manual_seed(0)
    mp, inst = state.multiplex, state.instances
    mp.weights = torch.softmax(torch.randn(mp.weights.shape, generator=g), dim=1)
    mp.light.normal_(0.0, 0.3, generator=g)
    inst.coef.normal_(0.0, 0.5, generator=g)
    inst.tex_code.normal_(0.0, 0.5, generator=g)
    if free_texture:
        inst.tex_free.normal_(0.0, 1.0, generator=g)
    if proportions:
        inst.stretch.normal_(0.0, 0.1, generator=g)
    fitter._shared_optimiser(state.model)              # the shared tensors require their gradient
    rows = torch.arange(4)

    def objective():
        for x in state.model.tensors().values():
            x.grad = None
        obj = fitter._batch_objective(state, rows, 32, True, True, None)
        obj.total.backward()
        return obj, {k: x.grad.clone() for k, x in state.model.tensors().items() if x.grad is not None}

    shared, shared_grads = objective()
    mp.start_own_codes(inst.coef, inst.tex_code)
    own, own_grads = objective()
    p = mp.weights[..., None]
    assert torch.allclose(own.mask_loss, shared.mask_loss, rtol=1e-5)
    assert torch.allclose(own.pixel_loss, shared.pixel_loss, rtol=1e-5)
    assert torch.allclose((p * own.coef.grad).sum(1), shared.coef.grad, rtol=1e-4, atol=1e-7)
    assert torch.allclose((p * own.code.grad).sum(1), shared.code.grad, rtol=1e-4, atol=1e-7)
    assert own_grads.keys() == shared_grads.keys()      # the free texture's basis takes no gradient
    for name, x in shared_grads.items():
        assert torch.allclose(own_grads[name], x, rtol=1e-4, atol=1e-7), name
    for a, b in zip(own.offsets, shared.offsets):
        assert torch.allclose(a.grad, b.grad, rtol=1e-4, atol=1e-7)
    if shading:
        assert torch.allclose(own.light.grad, shared.light.grad, rtol=1e-4, atol=1e-7)
    if proportions:
        assert own.stretch.grad.abs().max() > 0
        assert torch.allclose(own.stretch.grad, shared.stretch.grad, rtol=1e-4, atol=1e-7)
    if free_texture:
        assert own.tex_free.grad.abs().max() > 0
        assert torch.allclose(own.tex_free.grad, shared.tex_free.grad, rtol=1e-4, atol=1e-7)
    # the hypotheses' own gradients differ: each is its own loss's, not a share of the mixture
    assert (own.coef.grad[:, :, None] - own.coef.grad[:, None]).abs().amax(-1).amax((1, 2)).min() > 1e-6


def test_own_codes_are_weighed_by_the_category_texture_when_asked(collection):
    """With ``hypothesis_codes`` and ``category_texture_weights`` the softmin's pixel loss renders the mean texture,
    whatever each hypothesis's own texture codes: the shared codes' objective weighs the same."""
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config(grid=(4, 2), category_texture_weights=True, flip_texture=False)
    data, _ = prepare(col, col.subset("all")[:4], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    fitter._shared_optimiser(state.model)
    rows = torch.arange(4)
    shared = fitter._batch_objective(state, rows, 32, False, True, None)
    state.multiplex.start_own_codes(state.instances.coef, state.instances.tex_code)
    state.multiplex.tex_code.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(0))
    own = fitter._batch_objective(state, rows, 32, False, True, None)
    torch.testing.assert_close(own.weighing_pixel_loss, shared.weighing_pixel_loss, atol=1e-6, rtol=1e-5)
    assert (own.pixel_loss - shared.pixel_loss).abs().max() > 1e-4     # the codes do change the fitted render


def test_the_collection_ambient_is_learned_for_all_hypotheses_and_saved(collection, tmp_path):
    """The small collection's images are unshaded albedo, so the collection's ambient fraction must rise from a
    half towards 1 within a few rounds; the hypotheses' own ambient logits stay unused (0); the run's model keeps it."""
    from fitter.results.outputs import load_run_model

    run = tmp_path / "run"
    cfg = small_config(rounds=3, prune_round=1, restarts=False, collection_ambient=True)
    fit_collection(collection, run, cfg, progress=False, report=False, evaluate=False, write_instances=False)
    model, _, _ = load_run_model(run)
    assert float(torch.sigmoid(model.ambient)) > 0.6
    from fitter.checkpoint import read_checkpoint
    ckpt, _ = read_checkpoint(run / "checkpoint.pt", "fit")
    assert ckpt["multiplex"]["light"][..., 0].abs().max() == 0
    assert ckpt["multiplex"]["light"][..., 1:].abs().max() > 0
    assert torch.equal(ckpt["model"]["ambient"], model.ambient)
    assert torch.equal(model.frozen_copy("cpu").ambient, model.ambient)


def test_the_light_prior_pulls_every_hypothesis_light_towards_the_collections(collection):
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    data = None
    spread = {}
    for w in (0.0, 50.0):
        cfg = small_config(grid=(4, 2), flip_texture=False, w_light_prior=w)
        if data is None:
            data, _ = prepare(col, col.subset("all")[:6], size=32, padding=cfg.padding, progress=False)
        fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
        state = fitter.initial_state()
        state.multiplex.light.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
        cam, io, shared = (fitter._camera_optimisers(state.multiplex.k, cfg.lr_cam_rot),
                           fitter._instance_optimisers(state), fitter._shared_optimiser(state.model))
        mean = fitter._mean_light(state.multiplex)
        before = (state.multiplex.light - mean).norm(dim=-1).mean()
        for p in range(3):
            fitter._pass(state, 32, False, p, cam, io, shared)
        spread[w] = float((state.multiplex.light - fitter._mean_light(state.multiplex)).norm(dim=-1).mean() / before)
    assert spread[50.0] < spread[0.0] - 0.05, spread


@pytest.mark.slow
def test_refit_starts_a_fresh_model_under_the_winners_and_resumes_exactly(collection, tmp_path):
    cfg = dict(rounds=3, prune_round=1, restart_every=1)
    kw = dict(progress=False, report=False, evaluate=False, write_instances=False)
    full = tmp_path / "full"
    fit_collection(collection, full, small_config(**cfg, refit_rounds=2), **kw)
    rows = [json.loads(line) for line in (full / "log.jsonl").read_text().splitlines() if line.strip()]
    assert [(r["round"], r["K"], r.get("refit", False)) for r in rows[-3:]] == [(2, 4, False), (3, 1, True),
                                                                                (4, 1, True)]
    assert rows[-2]["n_modes"] == 2 and all(len(h) == 1 for h in json.loads((full / "multiplex.json").read_text()).values())
    # a finished RUN refitted by --resume, and a refit "killed" after its first round and resumed, are the
    # uninterrupted fit
    first = tmp_path / "first"
    fit_collection(collection, first, small_config(**cfg), **kw)
    fit_collection(collection, first, small_config(**cfg, refit_rounds=2), resume=True, **kw)
    part = tmp_path / "part"
    fit_collection(collection, part, small_config(**cfg, refit_rounds=1), **kw)
    fit_collection(collection, part, small_config(**cfg, refit_rounds=2), resume=True, **kw)
    a = json.loads((full / "multiplex.json").read_text())
    for other in (first, part):
        b = json.loads((other / "multiplex.json").read_text())
        assert all(np.allclose(a[i][0]["R"], b[i][0]["R"], atol=1e-6) for i in a)


def test_start_refit_keeps_each_winning_camera_and_light_and_resets_the_model(collection):
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.optimize import CollectionFitter
    from deformable.template import load_template

    cfg = small_config()
    col = load_collection(collection)
    data, _ = prepare(col, col.subset("all"), size=cfg.size, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path, subdivisions=1), data, cfg, progress=False)
    state = fitter.initial_state()
    mp = state.multiplex
    g = torch.Generator().manual_seed(0)
    mp.weights = torch.rand(mp.weights.shape, generator=g).softmax(1)
    mp.light = torch.randn(mp.light.shape, generator=g)
    state.model.mean += 0.1
    state.instances.coef += 1.0
    best = mp.weights.argmax(1)
    rows = torch.arange(mp.n)
    q, light = mp.q[rows, best].clone(), mp.light[rows, best].clone()
    fitter.start_refit(state)
    assert state.multiplex.k == 1 and torch.equal(state.multiplex.q[:, 0], q)
    assert torch.equal(state.multiplex.light[:, 0], light) and torch.all(state.multiplex.weights == 1)
    assert torch.equal(state.model.mean, fitter.initial_model().mean) and not state.instances.coef.any()


def test_shape_aspect_recovers_the_proportions_of_instances_stretched_by_their_axis_scales(collection, tmp_path):
    """``bench/shape_aspect.py``: instances that are the mean shape stretched by their meta.json axis scales give
    slope and correlation 1 on every axis; a uniform scale is the camera's and leaves the log-aspects at zero."""
    from bench.shape_aspect import aspect_capture, log_aspects
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.model import InstanceState, MorphableModel
    from fitter.state import FitState

    assert np.allclose(log_aspects(np.array([[2.0, 2.0, 2.0]])), 0.0)
    tmpl = load_template(load_collection(collection).template_path)
    free = torch.as_tensor(tmpl.free_verts(), dtype=torch.float32)
    model = MorphableModel.from_template(free, 2, (4, 8), 1, torch.full((3,), 0.5))
    rng = np.random.default_rng(0)
    scales = np.exp(rng.normal(0.0, 0.07, (12, 3)))
    inst = InstanceState.zeros(12, model)
    inst.residual = free[None] * (torch.as_tensor(scales, dtype=torch.float32)[:, None] - 1.0)
    ids = [f"i{n}" for n in range(12)]
    (tmp_path / "meta.json").write_text(json.dumps(
        {"instances": [{"id": i, "pose": {"axis_scale": s.tolist()}} for i, s in zip(ids, scales)]}))
    state = FitState(round=0, model=model, instances=inst, multiplex=None)
    for c in aspect_capture(state, tmpl, tmp_path, ids):
        assert abs(c["slope"] - 1.0) < 0.02 and c["corr"] > 0.999 and abs(c["fit_sd"] - c["true_sd"]) < 0.1
    inst.residual = free[None] * 0.1 * torch.arange(12.0)[:, None, None]         # uniform scales only
    assert all(c["fit_sd"] < 1e-3 for c in aspect_capture(state, tmpl, tmp_path, ids))


def test_proportions_recover_the_axis_scales_of_silhouettes_under_known_cameras(collection):
    """``proportions``: with the cameras right, descending the silhouette loss on the instances' stretch alone
    recovers the per-axis scales their masks were rendered with (the uniform part, the camera's, stays out)."""
    import dataclasses

    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import mask_distance_transform, prepare
    from fitter.model import proportion_scales
    from fitter.multiplex import render_hypotheses
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config(grid=(1, 1), prune_init_to=1, prune_to=1, texture=False, shading=False, proportions=True)
    data, _ = prepare(col, col.subset("all")[:4], size=48, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    mp, inst = state.multiplex, state.instances
    mp.q[:] = torch.nn.functional.normalize(torch.tensor([[0.9, 0.2, 0.3, 0.1], [0.8, -0.3, 0.2, 0.4],
                                                         [0.7, 0.4, -0.3, 0.2], [0.9, -0.1, -0.4, -0.2]]), dim=-1)[:, None]
    truth = torch.tensor([[0.12, -0.08, -0.04], [-0.1, 0.1, 0.0], [0.0, -0.12, 0.12], [0.08, 0.04, -0.12]])
    with torch.no_grad():
        verts = fitter.full_verts(fitter.template_free * proportion_scales(truth)[:, None, :])
        alpha, _ = render_hypotheses(verts[:, None], fitter.faces, mp.cameras, cfg.render_settings(48))
    masks = alpha[:, 0]
    fitter._sizes[48] = dataclasses.replace(fitter.at_size(48), masks=masks,
                                           dts=torch.stack([mask_distance_transform(m) for m in masks]))
    opt = fitter._instance_optimisers(state)["stretch"]
    opt.lr = 0.01
    rows = torch.arange(4)
    inst.stretch[:] = 0.3                                           # a uniform part: the camera's, ignored
    for _ in range(100):
        obj = fitter._batch_objective(state, rows, 48, False, False, None)
        obj.total.backward()
        inst.stretch[rows] += opt.update(rows, obj.stretch.grad)
    found = inst.stretch - inst.stretch.mean(1, keepdim=True)
    assert (found - truth).abs().max() < 0.03, (found, truth)
    assert (found - truth).abs().mean() < 0.015
    # the shape priors charge the deformation from the mean shape, not the proportions
    fitter.cfg = dataclasses.replace(cfg, w_mask=0.0, w_glap=0.0)
    obj = fitter._batch_objective(state, rows, 48, False, False, None)
    assert float(obj.total.detach()) < 1e-5 and float(found.abs().max()) > 0.1      # (only the norms' epsilon)


def test_asymmetric_poses_recover_antisymmetric_silhouettes_under_known_cameras(collection):
    """``asymmetry``: masks of the template posed asymmetrically (its basis shapes with opposite signs on the two
    halves) under known cameras; descending the silhouette loss on the instances' poses alone recovers them, which
    no symmetric shape can fit."""
    import dataclasses

    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import mask_distance_transform, prepare
    from fitter.model import asymmetric_pose
    from fitter.multiplex import render_hypotheses
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config(grid=(1, 1), prune_init_to=1, prune_to=1, texture=False, shading=False, asymmetry=True,
                       w_glap=0.0, w_def=0.0, w_asym=0.0, w_stretch=0.0)
    data, _ = prepare(col, col.subset("all")[:4], size=48, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    mp, inst, model = state.multiplex, state.instances, state.model
    mp.q[:] = torch.nn.functional.normalize(torch.tensor([[0.9, 0.2, 0.3, 0.1], [0.8, -0.3, 0.2, 0.4],
                                                         [0.7, 0.4, -0.3, 0.2], [0.9, -0.1, -0.4, -0.2]]), dim=-1)[:, None]
    truth = torch.tensor([[0.8, -0.5], [-0.6, 0.7], [0.5, 0.6], [-0.7, -0.4]])
    basis = model.basis[:model.n_active].detach()
    with torch.no_grad():
        symmetric = fitter.full_verts(fitter.template_free)[None].expand(4, -1, -1)
        verts = symmetric + asymmetric_pose(model.mean, basis, truth, fitter.sym)
        alpha, _ = render_hypotheses(verts[:, None], fitter.faces, mp.cameras, cfg.render_settings(48))
    masks = alpha[:, 0]
    fitter._sizes[48] = dataclasses.replace(fitter.at_size(48), masks=masks,
                                           dts=torch.stack([mask_distance_transform(m) for m in masks]))
    rows = torch.arange(4)
    start = fitter._batch_objective(state, rows, 48, False, False, None).mask_loss.detach()
    opt = fitter._instance_optimisers(state)["asym"]
    opt.lr = 0.02
    for _ in range(150):
        obj = fitter._batch_objective(state, rows, 48, False, False, None)
        obj.total.backward()
        inst.asym[rows] += opt.update(rows, obj.asym.grad)
    found = inst.asym[:, :model.n_active]
    assert (found - truth).abs().max() < 0.05, (found, truth)
    assert torch.all(torch.sign(found) == torch.sign(truth))
    end = fitter._batch_objective(state, rows, 48, False, False, None).mask_loss.detach()
    assert torch.all(end < 0.2 * start), (start, end)


@pytest.mark.slow
def test_side_check_turns_back_the_turned_winners_and_leaves_the_others(collection):
    """20 synthetic birds at their true cameras, 4 of them turned front to back, with codes that fit nothing: the
    check swaps exactly those 4 back (from 180 degrees off to within the alignment's precision: 30 steps on the mask
    of the template at 32 px, 4 to 25 degrees measured), resets only their codes, and
    leaves every other instance's camera and codes as they were."""
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.multiplex import Multiplex, moment_matched_scale_translation
    from fitter.optimize import CollectionFitter
    from fitter.run import ground_truth_quats
    from fitter.sides import front_back_turn, side_check

    col = load_collection(collection)
    cfg = small_config()
    data, _ = prepare(col, col.subset("all"), size=32, padding=cfg.padding, progress=False)
    gt = ground_truth_quats(col, list(data.ids), cfg.template_frame)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    N, turned = len(data.ids), [1, 6, 11, 16]
    q = gt.clone()
    q[turned] = front_back_turn(NDCCameras(torch.ones(4), torch.zeros(4, 2), gt[turned])).q
    s, t = moment_matched_scale_translation(fitter.full_verts(state.model.mean), fitter.faces, gt, data.masks,
                                            image_size=32)
    rows = torch.arange(N)
    state.multiplex = Multiplex.from_cameras(NDCCameras(s[rows, rows][:, None], t[rows, rows][:, None], q[:, None]))
    g = torch.Generator().manual_seed(1)
    state.instances.coef.copy_(0.05 * torch.randn(state.instances.coef.shape, generator=g))
    state.instances.tex_code.copy_(torch.randn(state.instances.tex_code.shape, generator=g))
    before = {name: x.clone() for name, x in state.instances.tensors().items()}
    q_before = state.multiplex.q.clone()

    events = side_check(state, fitter.at_size(32), cfg, fitter.faces, fitter.texel_uv, fitter.sym, flip=True)

    assert sorted(e["instance"] for e in events) == turned, events
    assert all(e["objective_turn"] < e["objective_winner"] for e in events)
    err = rotation_error_deg(state.multiplex.q[:, 0], gt)
    assert err[turned].max() < 30.0, err[turned]
    kept = [n for n in range(N) if n not in turned]
    assert torch.equal(state.multiplex.q[kept], q_before[kept])
    for name, x in state.instances.tensors().items():
        assert torch.equal(x[kept], before[name][kept]), name
        assert not x[turned].any(), name


def _close_range_collection(root, focal: float, distance: float = 1.8, size: int = 96):
    """Masks of a long shape (half-length 1, head and tail raised unequally: no view is its own turn) photographed
    by a pinhole camera of focal length ``focal`` pixels from ``distance`` half-lengths, 3/4 and side views just
    above the horizon, as cars are photographed; the same mesh is the template. Returns (root, true cameras)."""
    import math

    import cv2

    from deformable.cameras import PixelCamera, quat_from_azelcr, quat_mul, base_quaternion, quat_to_matrix
    from deformable.io import save_obj
    from deformable.rasterizer import soft_rasterize
    from deformable.template import icosphere

    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    v, f = icosphere(2)
    v = v * np.array([0.35, 1.0, 0.3])
    v[:, 2] += 0.5 * np.clip(-v[:, 1] - 0.4, 0, None) + 0.25 * np.clip(v[:, 1] - 0.6, 0, None)
    v -= v.mean(0)                   # centred as templates are loaded, so the cameras hold for its points
    save_obj(root / "template.obj", v, f)
    cams = {}
    for k, az in enumerate((40.0, 130.0, -50.0, -140.0, 75.0, -105.0)):
        el = 6.0 + 2.0 * k
        q = quat_mul(quat_from_azelcr(torch.tensor(math.radians(az)), torch.tensor(math.radians(el)),
                                      torch.tensor(0.0)), base_quaternion(torch.float64))
        cam = PixelCamera(quat_to_matrix(q).numpy(), focal / distance, np.array([size / 2.0, size / 2.0]), focal)
        ndc = torch.as_tensor(cam.project_canvas_ndc(v, size), dtype=torch.float32)[None]
        m = (soft_rasterize(ndc, torch.as_tensor(f), size, sigma=1e-6).alpha[0] > 0.5).numpy()
        img = np.full((size, size, 3), 200, np.uint8)
        img[m] = (60, 90, 150)
        cv2.imwrite(str(root / "images" / f"c{k}.png"), img)
        cv2.imwrite(str(root / "masks" / f"c{k}.png"), m.astype(np.uint8) * 255)
        cams[f"c{k}"] = PixelCamera(cam.R, cam.s, cam.t).to_json()     # the truth's rotation (files hold no focal)
    (root / "cameras.json").write_text(json.dumps(cams))
    return root


def test_from_a_turned_start_the_mask_brings_a_close_range_camera_back_only_with_the_focal_length(tmp_path):
    """The true shape, each true camera turned 8 degrees, refined on the mask loss (the fit's camera steps): in
    perspective with the photos' focal length the cameras come back towards the truth; in weak perspective the
    near end's magnification pulls them further away. (From the truth itself this mask loss at 64 px moves a
    camera of this smooth, nearly symmetric shape by about 3 degrees, in either projection.)"""
    import math

    from deformable.cameras import quat_from_axis_angle, quat_mul
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.sides import align_to_masks

    focal = 60.0
    col = _close_range_collection(tmp_path / "col", focal)
    gt = read_cameras_json(col / "cameras.json")
    ids = sorted(gt)
    data, _ = prepare(load_collection(col), ids, size=64, padding=0.05)
    tmpl = load_template(col / "template.obj", subdivisions=1)
    assert np.allclose(tmpl.centre, 0.0, atol=1e-9) and tmpl.scale == 1.0   # the cameras hold for its points
    verts = torch.as_tensor(tmpl.verts, dtype=torch.float32)[None].expand(len(ids), -1, -1).contiguous()
    ndc = [data.crops[n].camera_to_ndc(PixelCamera.from_json(dict(gt[i].to_json(), focal=focal)))
           for n, i in enumerate(ids)]
    s = torch.tensor([c[0] for c in ndc], dtype=torch.float32)
    t = torch.tensor(np.stack([c[1] for c in ndc]), dtype=torch.float32)
    q_true = torch.tensor(np.stack([c[2] for c in ndc]), dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    axes = torch.nn.functional.normalize(torch.randn(len(ids), 3, generator=g), dim=1)
    q0 = quat_mul(quat_from_axis_angle(axes, torch.full((len(ids),), math.radians(8.0))), q_true)
    inv_focal = torch.tensor([c.inv_focal_ndc(focal) for c in data.crops], dtype=torch.float32)
    cfg = FitConfig()
    errors = {}
    for name, f in (("perspective", inv_focal), ("weak", None)):
        start = NDCCameras(s, t, q0, f)[:, None]
        # the truth renders as the photos in perspective: the start is the only error
        out = align_to_masks(verts, tmpl.faces_tensor(), start, data, cfg, steps=60)
        errors[name] = rotation_error_deg(out.q[:, 0], q_true).numpy()
    assert np.median(errors["perspective"]) < 4.5 and errors["perspective"].max() < 8.0, errors
    assert np.median(errors["weak"]) > 12.0, errors


@pytest.mark.slow
def test_a_focal_length_recovers_the_cameras_of_close_range_photos_that_weak_perspective_misses(tmp_path):
    """The template is the true shape and held, the fit mask-only: what is left is the projection. Weak perspective
    takes the near end's magnification for a turn of the camera; the photos' focal length removes it."""
    focal = 60.0
    col = _close_range_collection(tmp_path / "col", focal)
    cfg = small_config(texture=False, shape_code_round=10 ** 6, grid=(8, 1), elevation=10.0, size=64,
                       coarse_size=64, rounds=10, prune_round=2, init_sizes=(32, 64), init_steps=(20, 10),
                       passes_per_round=8, restarts=False, init_max_roll=0.0, side_checks=())
    fit_collection(col, tmp_path / "weak", cfg, progress=False, report=False, write_instances=False)
    cfg.focal = focal
    persp = fit_collection(col, tmp_path / "persp", cfg, progress=False, report=False)
    e_weak, e_persp = rotation_errors(col, tmp_path / "weak"), rotation_errors(col, tmp_path / "persp")
    assert np.median(e_persp) < 7.0 and e_persp.max() < 20.0, e_persp
    assert np.median(e_weak) > 15.0, e_weak
    # the evaluation renders the fitted meshes with the cameras' focal length: they cover the masks
    assert persp["metrics"]["masks"]["soft"] > 0.9, persp["metrics"]["masks"]
    assert json.loads((tmp_path / "persp" / "config.json").read_text())["focal"] == focal
    fitted = json.loads((tmp_path / "persp" / "cameras.json").read_text())
    assert all(c["focal"] == focal for c in fitted.values())            # the cameras say how they project
    assert "focal" not in next(iter(json.loads((tmp_path / "weak" / "cameras.json").read_text()).values()))


def test_the_stretch_prior_charges_a_spike_and_nothing_for_a_moderate_deformation(collection):
    """The fitter's shape priors with ``w_stretch``: a free vertex drawn out five times its edges' length pays
    ``w_stretch`` times :func:`fitter.losses.edge_stretch_loss` on top of the other priors; the template stretched
    by 30% along one axis pays nothing more."""
    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.inputs.preprocess import prepare
    from fitter.losses import edge_stretch_loss
    from fitter.optimize import CollectionFitter

    col = load_collection(collection)
    cfg = small_config()
    data, _ = prepare(col, col.subset("all")[:2], size=32, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    model = fitter.initial_state().model
    mean = model.mean
    stretched = mean * torch.tensor([1.0, 1.3, 1.0])
    spiked = mean.clone()
    tip = int(mean[:, 2].argmin())
    spiked[tip, 2] -= 5.0 * float(fitter.edge_lengths.median())
    free = torch.stack([stretched, spiked])
    coef = torch.zeros(2, 0)
    code = torch.zeros(2, cfg.n_tex_modes)
    residual = torch.zeros_like(free)

    def priors(w: float, rows) -> float:
        fitter.cfg.w_stretch = w
        verts = fitter.full_verts(free[rows])
        return float(fitter._instance_regularisers(verts, free[rows], coef[rows], residual[rows], code[rows], model))

    try:
        assert priors(1.0, [0]) == pytest.approx(priors(0.0, [0]), abs=1e-7)
        spike_cost = priors(1.0, [1]) - priors(0.0, [1])
        verts = fitter.full_verts(free[[1]])
        expected = float(edge_stretch_loss(verts, fitter.edges, fitter.edge_lengths, cfg.stretch_free))
        assert expected > 0 and spike_cost == pytest.approx(expected, rel=1e-4)
    finally:
        fitter.cfg.w_stretch = FitConfig().w_stretch
