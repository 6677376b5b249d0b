"""A collection fitted by 2 processes (gloo over loopback) follows the 1-process fit, and resumes exactly.

Tolerance: the 2-process run takes the same global mini-batches, restarts and prunes as one process; only the
float reduction order of the shared gradient differs (each rank sums its rows of a batch, then gloo sums the
ranks; one process sums the batch in one go), and smaller per-rank renders may vectorise differently. Those
rounding differences of ~1e-7 grow through the alternation; after the few rounds here every camera hypothesis
stays within a degree of the 1-process one (measured: 0.007 degrees at most here, 0.13 on 20 instances over
5 rounds) and the same hypotheses survive pruning and restarts.
"""
import json
import shutil

import numpy as np
import pytest
import torch

from fitter.config import FitConfig
from fitter.distributed import launch_local, shard_bounds
from fitter.run import fit_collection
from fitter.synthetic import CameraDistribution, SyntheticConfig, make_collection

ROUNDS, CUT = 4, 2  # the interrupted run stops after round CUT (before the pruning of round 2)
QUIET = dict(progress=False, report=False, evaluate=False, write_instances=False)


def small_config(**kw) -> FitConfig:
    cfg = FitConfig(init_sizes=(32,), init_steps=(12,), coarse_size=32, size=40, rounds=ROUNDS, prune_round=2,
                    passes_per_round=2, restart_every=1, restart_max_evals=20, restart_size=32, n_modes=2,
                    initial_modes=1, grow_every=2, residual_round=1, restart_polish_steps=4,
                    side_checks=(0.75,), side_check_steps=20, side_check_align_steps=10)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def two_process_fits(collection, root, dist=None):
    """In each of the 2 ranks: an uninterrupted fit, and one interrupted after round CUT and resumed (a copy of
    its checkpoint is kept for a 1-process resume)."""
    fit_collection(collection, root / "two", small_config(), dist=dist, **QUIET)
    fit_collection(collection, root / "part", small_config(rounds=CUT), dist=dist, **QUIET)
    if dist.is_main:
        shutil.copytree(root / "part", root / "part_for_one")
    dist.barrier()
    return fit_collection(collection, root / "part", small_config(), resume=True, dist=dist, **QUIET)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("dist")
    collection = root / "collection"
    cams = CameraDistribution(width=(120, 150), height=(100, 130))
    make_collection(collection, SyntheticConfig(n=12, n_test=0, seed=3, camera=cams, mc_resolution=48), sheet=False)
    fit_collection(collection, root / "one", small_config(), **QUIET)
    summaries = launch_local(2, two_process_fits, collection, root)
    # the 2-process checkpoint after round CUT, resumed by one process
    fit_collection(collection, root / "part_for_one", small_config(), resume=True, **QUIET)
    return root, summaries


def hypothesis_angles(a, b) -> np.ndarray:
    """Degrees between corresponding hypotheses of two RUNs' multiplex.json (instances x K)."""
    ma = json.loads((a / "multiplex.json").read_text())
    mb = json.loads((b / "multiplex.json").read_text())
    assert list(ma) == list(mb)
    out = []
    for i in ma:
        assert len(ma[i]) == len(mb[i])
        for ha, hb in zip(ma[i], mb[i]):
            c = (np.trace(np.array(ha["R"]).T @ np.array(hb["R"])) - 1) / 2
            out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.array(out)


def restart_events(run) -> list[tuple]:
    return [(e["round"], e["instance"], e["hypothesis"], e["reason"], e["accepted"])
            for e in json.loads((run / "restarts.json").read_text())]


def test_two_processes_follow_one(runs):
    root, summaries = runs
    one, two = root / "one", root / "two"
    ang = hypothesis_angles(one, two)
    assert ang.max() < 1.0, np.sort(ang)[-5:]            # every hypothesis, so the same ones survived pruning
    assert restart_events(one) == restart_events(two)   # same restarts, same instances, same outcome
    assert len(restart_events(one)) > 0
    ca = json.loads((one / "cameras.json").read_text())
    cb = json.loads((two / "cameras.json").read_text())
    assert list(ca) == list(cb)
    la = [json.loads(x) for x in (one / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (two / "log.jsonl").read_text().splitlines()]
    assert [e["K"] for e in la] == [e["K"] for e in lb] and la[-1]["K"] == 4
    # the side check's texture is the whole collection's on every rank, so both make the same swaps
    def swaps(log):
        return [[(s["instance"], s["hypothesis"]) for s in e["side_swaps"]] for e in log if "side_swaps" in e]
    assert swaps(la) == swaps(lb) and "side_swaps" in la[-1]
    assert abs(la[-1]["mask"] - lb[-1]["mask"]) < 1e-3 * la[-1]["mask"] + 1e-6
    za, zb = np.load(one / "model" / "model.npz"), np.load(two / "model" / "model.npz")
    assert za["basis"].shape == zb["basis"].shape == (2,) + za["mean"].shape  # the basis grew in both
    assert np.abs(za["mean"] - zb["mean"]).max() < 1e-3
    assert summaries[0]["processes"] == 2 and summaries[0]["instances"] == 12
    assert not (two / "checkpoint.pt").exists() and (two / "checkpoint" / "shared.pt").exists()


def test_resumed_distributed_run_equals_uninterrupted(runs):
    root, _ = runs
    two, part = root / "two", root / "part"
    assert hypothesis_angles(two, part).max() < 1e-3
    ma = json.loads((two / "multiplex.json").read_text())
    mb = json.loads((part / "multiplex.json").read_text())
    for i in ma:
        for ha, hb in zip(ma[i], mb[i]):
            assert np.allclose(ha["R"], hb["R"], atol=1e-6) and abs(ha["weight"] - hb["weight"]) < 1e-6
    za, zb = np.load(two / "model" / "model.npz"), np.load(part / "model" / "model.npz")
    for k in ("mean", "basis", "coef", "tex_mean", "tex_basis", "tex_code"):
        assert np.allclose(za[k], zb[k], atol=1e-6), k
    assert restart_events(two) == restart_events(part)
    # only the last round's shards are kept
    assert sorted(p.name for p in (part / "checkpoint").iterdir()) == [
        "shard-r00004-00000-of-00002.pt", "shard-r00004-00001-of-00002.pt", "shared.pt"]


def test_a_distributed_checkpoint_resumes_on_one_process(runs):
    """Resharding: the schedule is global, so 2 shards resume on 1 process (up to reduction order)."""
    root, _ = runs
    resumed = root / "part_for_one"
    assert hypothesis_angles(root / "two", resumed).max() < 1.0
    assert restart_events(root / "two") == restart_events(resumed)
    # the one process wrote its own checkpoint and dropped the stale shards
    assert (resumed / "checkpoint.pt").exists() and not (resumed / "checkpoint").exists()


def test_shard_bounds_split_evenly_and_refuse_more_ranks_than_instances():
    assert [shard_bounds(10, 3, r) for r in range(3)] == [(0, 4), (4, 7), (7, 10)]
    assert [shard_bounds(4, 4, r) for r in range(4)] == [(0, 1), (1, 2), (2, 3), (3, 4)]
    with pytest.raises(ValueError, match="3 processes for 2 instances"):
        shard_bounds(2, 3, 0)


def test_slice_and_concatenate_a_state_round_trip():
    from deformable.cameras import NDCCameras
    from fitter.model import InstanceState
    from fitter.multiplex import Multiplex
    from fitter.state import FitState
    from fitter.results.outputs import _cat_rows, slice_state
    from fitter.row_adam import RowAdam
    n, K = 5, 3
    mp = Multiplex.from_cameras(NDCCameras(torch.rand(n, K), torch.rand(n, K, 2), torch.rand(n, K, 4)))
    inst = InstanceState(coef=torch.rand(n, 2), residual=torch.rand(n, 7, 3), tex_code=torch.rand(n, 2))
    opt = RowAdam((n, K, 3), 0.1)
    opt.m.uniform_()
    state = FitState(round=3, model=None, instances=inst, multiplex=mp,
                     optim={"shared": {"x": 1}, "cam": {"rot": opt.state_dict()}, "inst": {}})
    parts = [slice_state(state, 0, 2), slice_state(state, 2, 5)]
    assert parts[1].instances.coef.shape == (3, 2) and parts[1].optim["shared"] == {"x": 1}
    back = _cat_rows([p.optim["cam"] for p in parts])
    assert torch.equal(back["rot"]["m"], opt.m) and back["rot"]["lr"] == 0.1
    assert torch.equal(_cat_rows([p.multiplex.tensors() for p in parts])["q"], mp.q)


def ddp_train(run, collection, out, dist=None):
    from learn.train import TrainConfig, train_amortized
    cfg = TrainConfig(epochs=2, batch_size=4, lr=3e-3, size=32, width=8, render_size=16, render_samples=1,
                      novel_views=0, bn_recalibrate=1)
    return train_amortized(run, collection, out, cfg, progress=False, dist=dist)


def test_amortize_trains_with_distributed_data_parallel(runs):
    """2 ranks, DDP: every rank takes the same number of steps (rank 0 writes) and the log covers all photos."""
    root, _ = runs
    out = root / "ddp"
    summaries = launch_local(2, ddp_train, root / "two", root / "collection", out)
    assert summaries[0]["instances"] == 12 and summaries[1] == {"out": str(out), "epochs": 2, "instances": 12,
                                                                 "rank": 1}
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log if "loss" in e] == [0, 1] and log[-1].get("bn_recalibrated")
    assert all(np.isfinite(e["loss"]) for e in log if "loss" in e)
    w = torch.load(out / "weights.pt", weights_only=False)
    assert not any(k.startswith("module.") for k in w["state_dict"])  # the bare network, loadable without DDP


def _batch_view(n_global: int, world: int, rank: int, order: str):
    """What CollectionFitter._batches reads, for rank ``rank`` of ``world`` (no process group needed)."""
    from types import SimpleNamespace
    from fitter.distributed import DistContext
    lo, hi = shard_bounds(n_global, world, rank)
    dist = None if world == 1 else DistContext(rank=rank, world=world, device=torch.device("cpu"), offset=lo)
    return SimpleNamespace(cfg=FitConfig(batch_order=order), n_global=n_global, n=hi - lo, offset=lo, dist=dist,
                           device=torch.device("cpu"))


@pytest.mark.parametrize("order", ["random", "stratified"])
def test_every_rank_takes_its_rows_of_the_same_global_batches(order):
    from fitter.optimize import CollectionFitter
    n, world = 103, 4
    one = CollectionFitter._batches(_batch_view(n, 1, 0, order), 15, seed=5)
    parts = [CollectionFitter._batches(_batch_view(n, world, r, order), 15, seed=5) for r in range(world)]
    assert sorted(torch.cat([rows for rows, _ in one]).tolist()) == list(range(n))   # a partition
    for j, (rows, B) in enumerate(one):
        assert B == len(rows) and all(p[j][1] == B for p in parts)
        got = torch.cat([p[j][0] + shard_bounds(n, world, r)[0] for r, p in enumerate(parts)])
        assert sorted(got.tolist()) == sorted(rows.tolist())
    if order == "stratified":  # every rank holds its share of every batch, +- 1 (random: binomial shares)
        for j, (rows, B) in enumerate(one):
            shares = [len(p[j][0]) for p in parts]
            assert max(shares) - min(shares) <= 2, shares
        assert [len(r) for r, _ in one].count(15) == 6


def test_stratified_batches_are_random_but_reproducible():
    from fitter.optimize import stratified_batches
    a = stratified_batches(50, 7, torch.Generator().manual_seed(1))
    b = stratified_batches(50, 7, torch.Generator().manual_seed(1))
    c = stratified_batches(50, 7, torch.Generator().manual_seed(2))
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and not all(torch.equal(x, y) for x, y in zip(a, c))
    assert len(a) == 8 and max(len(x) for x in a) == 7
    assert stratified_batches(3, 10, torch.Generator().manual_seed(0))[0].sort().values.tolist() == [0, 1, 2]
