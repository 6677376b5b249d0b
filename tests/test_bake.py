"""The written textures are each instance's own, baked under its final camera, and baking changes nothing else."""
import pytest
import torch
import torch.nn.functional as F

from deformable.template import load_template
from fitter.inputs.collection import load_collection
from fitter.inputs.preprocess import prepare
from fitter.model import texture_logits
from fitter.multiplex import Multiplex, moment_matched_scale_translation
from fitter.optimize import CollectionFitter
from fitter.run import ground_truth_quats
from fitter.synthetic import CameraDistribution, SyntheticConfig, make_collection
from deformable.cameras import NDCCameras
from tests.test_fit_e2e import small_config


@pytest.fixture(scope="module")
def at_the_truth(tmp_path_factory):
    """A fitter and a state of 12 synthetic birds at their true cameras, under the category's mean texture."""
    root = tmp_path_factory.mktemp("bake")
    make_collection(root, SyntheticConfig(n=12, n_test=0, seed=5, camera=CameraDistribution(), mc_resolution=48),
                    sheet=False)
    col = load_collection(root)
    cfg = small_config(size=64)
    data, _ = prepare(col, col.subset("all"), size=64, padding=cfg.padding, progress=False)
    fitter = CollectionFitter(load_template(col.template_path), data, cfg, progress=False)
    state = fitter.initial_state()
    gt = ground_truth_quats(col, list(data.ids), cfg.template_frame)
    s, t = moment_matched_scale_translation(fitter.full_verts(state.model.mean), fitter.faces, gt, data.masks,
                                            image_size=64)
    rows = torch.arange(len(data.ids))
    state.multiplex = Multiplex.from_cameras(NDCCameras(s[rows, rows][:, None], t[rows, rows][:, None], gt[:, None]))
    return fitter, state


def test_baked_textures_follow_each_image_and_leave_the_fit_alone(at_the_truth):
    fitter, state = at_the_truth
    before = {name: x.clone() for part in (state.instances, state.multiplex) for name, x in part.tensors().items()}
    textures, losses = fitter.baked_textures(state)
    H, W = fitter.cfg.bake_uv_size
    assert textures.shape == (12, 3, H, W)
    assert textures.min() >= 0 and textures.max() <= 1
    # From the untrained model's flat colour each instance's own pattern takes its pixel loss down (measured:
    # 0.71 -> 0.43 median, at most 0.70 of the start; the rest is the template's outline against the deformed
    # instances', which no texture mends; 200 steps reach 0.41).
    ratio = losses[:, 1] / losses[:, 0]
    assert ratio.max() < 0.8 and ratio.median() < 0.65, losses
    for part in (state.instances, state.multiplex):
        for name, x in part.tensors().items():
            assert torch.equal(x, before[name]), name


def test_no_bake_steps_writes_the_low_rank_textures(at_the_truth):
    fitter, state = at_the_truth
    cfg = fitter.cfg
    try:
        cfg.bake_steps = 0
        textures, losses = fitter.baked_textures(state)
    finally:
        cfg.bake_steps = 60
    low_rank = texture_logits(state.model.tex_mean, state.model.tex_basis, state.instances.tex_code)
    expected = torch.sigmoid(F.interpolate(low_rank, size=cfg.bake_uv_size, mode="bilinear", align_corners=False))
    assert torch.allclose(textures, expected)
    assert torch.equal(losses[:, 0], losses[:, 1])


def test_an_untextured_fit_bakes_nothing(at_the_truth):
    fitter, state = at_the_truth
    try:
        fitter.cfg.texture = False
        assert fitter.baked_textures(state) is None
    finally:
        fitter.cfg.texture = True
