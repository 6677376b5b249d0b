"""What a fit RUN folder holds, written from a :class:`~fitter.optimize.FitState` (the documented interface).

    RUN/cameras.json          best camera per instance (pixel cameras of the original image, deformable.cameras)
    RUN/multiplex.json        every hypothesis per instance with its softmin weight and losses
    RUN/model/template.obj    the template as fitted: centred, scaled and symmetrised (the frame of every mesh here)
    RUN/model/mean.obj|.png   the mean shape with the mean texture
    RUN/model/model.npz       mean shape, basis, coefficients, residuals, texture mean/basis/codes, symmetry, ambient,
                              the instances' proportions (``stretch``, with ``FitConfig.proportions``)
    RUN/instances/<id>.obj    each fitted instance (template frame) with its texture <id>.png (baked under its
                              final camera, fitter.bake; the low-rank one with ``bake_steps`` 0)
    RUN/template.json         the template: its file, frame (up / forward), whether it was homogenised, notes, and the
                              placement of the meshes (scale, centre: a file point is mesh / scale + R^T centre)
    RUN/model/mean_file.obj, RUN/instances_file/<id>.obj
                              optional (``fit_collection(file_meshes=True)``, ``--file-meshes``): the template
                              file's own mesh carried by each fitted deformation (:func:`write_file_meshes`)
    RUN/config.json, RUN/log.jsonl (one line per round), RUN/restarts.json, RUN/skipped.json
    RUN/checkpoint.pt         resumable state (after every round; checksummed and fingerprinted, fitter.checkpoint)
    RUN/checkpoint/           the same for a distributed fit: shared.pt (the shared part and the list of shards)
                              and shard-r<round>-<rank>-of-<P>.pt (each rank's instances), see save_sharded_checkpoint

Every file is written atomically (:mod:`deformable.atomic`), so a kill during :func:`write_run` leaves each file
old or new, never torn, and a resume rewrites them all. No file holds a NaN: :func:`roll_back_non_finite` replaces
non-finite instance state by its last finite value (or the mean) first, and the run's summary counts it.

Projecting ``instances/<id>.obj`` with ``cameras.json[id]`` reproduces the fitted silhouette in the original image.

Frames: the cameras (``cameras.json``, ``multiplex.json``) and meshes (``*.obj``) are in the axes of the template
*file's* frame (``config.json``'s ``up`` / ``forward``, :mod:`deformable.frame`), centred and scaled as the fitted
template, so they compare directly with a user's ground truth. ``model/model.npz`` holds the model in cmfit's own
frame (z up, -y forward), which the amortisation and the report work in; :func:`read_run_cameras` gives the
cameras in either frame.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deformable import atomic
from deformable.cameras import PixelCamera
from deformable.frame import TemplateFrame
from deformable.io import load_mesh, save_obj
from deformable.transfer import bind_to_surface, interpolate, transfer
from fitter.checkpoint import CheckpointError, read_checkpoint, sha256_file, sha256_text, write_checkpoint
from fitter.inputs.collection import CollectionError, read_cameras_json, write_cameras_json
from fitter.model import InstanceState, MorphableModel, instance_textures, state_verts
from fitter.multiplex import Multiplex
from fitter.state import FitState
from deformable.symmetry import Symmetry
from deformable.template import Template

__all__ = ["RunFiles", "read_run_files", "read_run_json", "read_run_edge_stretch", "save_checkpoint",
           "load_checkpoint", "save_sharded_checkpoint", "load_sharded_checkpoint", "slice_state", "gather_state",
           "fit_fingerprint", "instance_meshes", "iter_instance_meshes", "pixel_cameras", "write_run", "load_run_model",
           "load_run_template", "load_run_frame", "read_run_cameras", "camera_to_file", "camera_from_file",
           "FiniteTracker", "roll_back_non_finite", "finite_json", "write_file_meshes", "write_template_json",
           "load_run_placement"]

log = logging.getLogger(__name__)

# Settings a resume may change: how far to go and how the textures are written, not what the state is.
_RESUMABLE = ("rounds", "refit_rounds", "bake_steps", "bake_uv_size")


def fit_fingerprint(config, ids: list[str], template_path: str | Path | None) -> dict:
    """What a fit's state depends on: the template file's content, the instance ids and every setting but the
    number of rounds. A template of the same vertex count but other content fits a different model, so the
    content (not the name or the size) is hashed."""
    fp = {"template sha256": sha256_file(template_path) if template_path is not None else None,
          "instances": len(ids), "instance ids sha256": sha256_text("\n".join(ids))}
    fp.update({f"setting {k}": v for k, v in config.to_json().items() if k not in _RESUMABLE})
    return fp


def save_checkpoint(path: Path, state, config, ids: list[str], fingerprint: dict | None = None) -> None:
    """Atomically write everything needed to resume (a kill mid-write leaves the previous checkpoint), with a
    checksum and ``fingerprint`` (default: :func:`fit_fingerprint` without a template)."""
    payload = {
        "round": state.round, "config": config.to_json(), "ids": list(ids),
        "model": state.model.tensors(), "n_active": state.model.n_active,
        "instances": state.instances.tensors(), "multiplex": state.multiplex.tensors(),
        "history": state.history, "restarts": state.restarts, "optim": state.optim,
        "rng": torch.get_rng_state(),
    }
    if fingerprint is None:
        fingerprint = fit_fingerprint(config, ids, None)
    write_checkpoint(path, payload, fingerprint, kind="fit")


def _setting_defaults(config) -> dict:
    """Every setting's default, as a checkpoint fingerprint names it: a setting added after a checkpoint was written
    counts as its default (fitter.checkpoint.read_checkpoint)."""
    return {f"setting {k}": v for k, v in type(config)().to_json().items()}


def _read_resumable(path: Path, kind: str, config, ids: list[str], device, fingerprint: dict | None):
    """A fit checkpoint's payload (``kind`` "fit" or "fit-shared") and the fingerprint it was checked against,
    refused as :func:`load_checkpoint` documents."""
    if fingerprint is None:
        fingerprint = fit_fingerprint(config, ids, None)
    d, _ = read_checkpoint(path, kind, fingerprint, map_location=device, defaults=_setting_defaults(config))
    if d["ids"] != list(ids):  # the fingerprint's hash already differs; this names the instances
        raise CheckpointError(f"{path}: checkpoint was made for other instances; remove it or fit into another --out")
    if d["round"] > config.total_rounds:
        refit = f" and --refit-rounds {config.refit_rounds}" if config.refit_rounds else ""
        raise CheckpointError(f"{path}: checkpoint has done {d['round']} rounds, more than --rounds {config.rounds}"
                              f"{refit}; resume with --rounds {d['round']} or more, or fit into another --out")
    return d, fingerprint


def _model_of(d: dict) -> MorphableModel:
    """The morphable model saved in a checkpoint payload."""
    m = d["model"]
    return MorphableModel(m["mean"], m["basis"], d["n_active"], m["tex_mean"], m["tex_basis"], m.get("ambient"))


def load_checkpoint(path: Path, config, ids: list[str], device="cpu", fingerprint: dict | None = None):
    """The FitState saved by :func:`save_checkpoint`.

    Raises:
        fitter.checkpoint.CheckpointError naming the file: unreadable, corrupt (checksum), made for other inputs
        or settings (``fingerprint``, default: :func:`fit_fingerprint` without a template; the entries that
        differ are named), or further along than ``config.total_rounds`` (a resume never goes back).
    """
    d, _ = _read_resumable(path, "fit", config, ids, device, fingerprint)
    model = _model_of(d)
    inst = InstanceState(**d["instances"])
    mp = Multiplex(**d["multiplex"])
    torch.set_rng_state(d["rng"])
    return FitState(round=d["round"], model=model, instances=inst, multiplex=mp, history=d["history"],
                    restarts=d["restarts"], optim=d["optim"])


def _rows(x, start: int, stop: int):
    """Rows [start, stop) of every row tensor in a (nested) state dict; scalars (learning rates) unchanged."""
    if isinstance(x, torch.Tensor):
        return x[start:stop].clone()
    if isinstance(x, dict):
        return {k: _rows(v, start, stop) for k, v in x.items()}
    return x


def _cat_rows(parts: list):
    """The row-wise concatenation of state dicts of the same structure (inverse of :func:`_rows`)."""
    first = parts[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(parts)
    if isinstance(first, dict):
        return {k: _cat_rows([p[k] for p in parts]) for k in first}
    return first


def slice_state(state, start: int, stop: int):
    """The FitState of instances [start, stop) of ``state``: per-instance tensors and their optimiser moments
    sliced, the shared part (model, shared Adam, history, restarts) kept. How a distributed run takes its block of
    a checkpoint written by another number of processes."""
    optim = dict(state.optim)
    for part in ("cam", "inst"):
        if part in optim:
            optim[part] = _rows(optim[part], start, stop)
    return FitState(round=state.round, model=state.model,
                    instances=InstanceState(**_rows(state.instances.tensors(), start, stop)),
                    multiplex=Multiplex(**_rows(state.multiplex.tensors(), start, stop)),
                    history=state.history, restarts=state.restarts, optim=optim)


def gather_state(state, dist):
    """The FitState of the whole collection from every rank's block (all-gathered; a collective). The optimiser
    moments are left out: what the RUN folder is written from."""
    return FitState(round=state.round, model=state.model,
                    instances=InstanceState(**{k: dist.gather_rows(x) for k, x in state.instances.tensors().items()}),
                    multiplex=Multiplex(**{k: dist.gather_rows(x) for k, x in state.multiplex.tensors().items()}),
                    history=state.history, restarts=state.restarts)


SHARED_NAME = "shared.pt"


def _shard_name(round_: int, rank: int, world: int) -> str:
    return f"shard-r{round_:05d}-{rank:05d}-of-{world:05d}.pt"


def save_sharded_checkpoint(folder: Path, state, config, ids: list[str], fingerprint: dict, dist) -> None:
    """A distributed fit's checkpoint (a collective: every rank calls it after the same round).

    Each rank writes its instances (rows [offset, offset + n) of the collection: instance state, multiplex, their
    RowAdam moments) to ``shard-r<round>-<rank>-of-<P>.pt``; after a barrier rank 0 writes ``shared.pt`` (model,
    shared Adam, history, restarts, RNG and the list of the round's shards with their rows) and then removes the
    shards of earlier rounds. ``shared.pt`` is replaced atomically and only names complete shards, so a kill at any
    moment (a rank dying mid-write) leaves a consistent checkpoint of the last or the previous round. The folder
    must be on a file system every rank sees (multi-node runs: a shared RUN folder).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lo, hi = dist.offset, dist.offset + state.instances.coef.shape[0]
    name = _shard_name(state.round, dist.rank, dist.world)
    optim = {k: v for k, v in state.optim.items() if k in ("cam", "inst")}
    shard = {"round": state.round, "start": lo, "stop": hi, "instances": state.instances.tensors(),
             "multiplex": state.multiplex.tensors(), "optim": optim}
    write_checkpoint(folder / name, shard, dict(fingerprint, shard=[lo, hi]), kind="fit-shard")
    ranges = dist.gather_objects((name, lo, hi))
    dist.barrier()  # every shard of the round is on disk before shared.pt names them
    if dist.is_main:
        shared = {"round": state.round, "config": config.to_json(), "ids": list(ids), "world": dist.world,
                  "shards": ranges, "model": state.model.tensors(), "n_active": state.model.n_active,
                  "history": state.history, "restarts": state.restarts,
                  "optim": {"shared": state.optim.get("shared", {})}, "rng": torch.get_rng_state()}
        write_checkpoint(folder / SHARED_NAME, shared, fingerprint, kind="fit-shared")
        keep = {r[0] for r in ranges}
        for old in folder.glob("shard-r*.pt"):
            if old.name not in keep and old.name < _shard_name(state.round, 0, 0):  # earlier rounds only
                old.unlink(missing_ok=True)


def load_sharded_checkpoint(folder: Path, config, ids: list[str], start: int, stop: int, device="cpu",
                            fingerprint: dict | None = None):
    """Instances [start, stop) and the shared part of a checkpoint of :func:`save_sharded_checkpoint`, whatever
    number of processes wrote it (the rows are read from the shards that hold them), as a FitState.

    Raises:
        fitter.checkpoint.CheckpointError naming the file as :func:`load_checkpoint` does, and when a shard that
        ``shared.pt`` names is missing, of another round or holds other rows.
    """
    folder = Path(folder)
    path = folder / SHARED_NAME
    d, fingerprint = _read_resumable(path, "fit-shared", config, ids, device, fingerprint)
    defaults = _setting_defaults(config)
    parts = []
    for name, lo, hi in d["shards"]:
        if hi <= start or lo >= stop:
            continue
        spath = folder / name
        try:
            sd, _ = read_checkpoint(spath, "fit-shard", dict(fingerprint, shard=[lo, hi]), map_location=device,
                                    defaults=defaults)
        except CheckpointError as e:
            raise CheckpointError(f"{e} (a shard of {path}, round {d['round']})") from None
        if sd["round"] != d["round"] or (sd["start"], sd["stop"]) != (lo, hi):
            raise CheckpointError(f"{spath}: shard of round {sd['round']} rows {sd['start']}-{sd['stop']}, but "
                                  f"{path} expects round {d['round']} rows {lo}-{hi}; remove the folder and fit again")
        a, b = max(start, lo) - lo, min(stop, hi) - lo
        parts.append({k: _rows(sd[k], a, b) for k in ("instances", "multiplex", "optim")})
    covered = sum(p["instances"]["coef"].shape[0] for p in parts)
    if covered != stop - start:
        raise CheckpointError(f"{path}: its shards hold {covered} of instances {start}-{stop}; the checkpoint is "
                              "incomplete; remove the folder and fit again")
    rows = _cat_rows(parts)
    model = _model_of(d)
    optim = dict(rows["optim"], shared=d["optim"]["shared"]) if rows["optim"] else {}
    torch.set_rng_state(d["rng"])
    return FitState(round=d["round"], model=model, instances=InstanceState(**rows["instances"]),
                    multiplex=Multiplex(**rows["multiplex"]), history=d["history"], restarts=d["restarts"],
                    optim=optim)


@torch.no_grad()
def instance_meshes(template, state, rows: torch.Tensor | None = None):
    """Full vertices (B, V, 3) and UV textures (B, 3, H, W) of instances (all, or ``rows``).

    Args:
        template: the fitted :class:`~deformable.template.Template` (its symmetry completes the free vertices).
    """
    model, inst = state.model, state.instances
    if rows is None:
        rows = torch.arange(inst.coef.shape[0], device=inst.coef.device)
    verts = state_verts(model, inst, template.symmetry, rows)
    tex_free = None if inst.tex_free is None else inst.tex_free[rows]
    uv = instance_textures(model.tex_mean, model.tex_basis, inst.tex_code[rows], tex_free)
    return verts, uv


def iter_instance_meshes(template, state, chunk: int = 64):
    """``(row, verts (V, 3), uv (3, H, W))`` of every instance, computed ``chunk`` instances at a time so that
    memory does not grow with the collection."""
    n = state.instances.coef.shape[0]
    for start in range(0, n, chunk):
        rows = torch.arange(start, min(start + chunk, n), device=state.instances.coef.device)
        verts, uv = instance_meshes(template, state, rows)
        for j, r in enumerate(rows.tolist()):
            yield r, verts[j], uv[j]


def pixel_cameras(state, crops, focal: float | None = None) -> list[list]:
    """Every hypothesis of every instance as a PixelCamera of the original image: [instance][hypothesis]; of focal
    length ``focal`` pixels where the fit was in perspective (``FitConfig.focal``)."""
    mp = state.multiplex
    s, t, q = mp.s.cpu().double().numpy(), mp.t.cpu().double().numpy(), mp.q.cpu().double().numpy()
    return [[crops[i].camera_from_ndc(s[i, k], t[i, k], q[i, k], focal) for k in range(mp.k)] for i in range(mp.n)]


def camera_to_file(cam: PixelCamera, frame: TemplateFrame) -> PixelCamera:
    """A camera on cmfit-frame points as the same camera on the template file's frame."""
    return cam.with_rotation(frame.rotation_to_file(cam.R))


def camera_from_file(cam: PixelCamera, frame: TemplateFrame) -> PixelCamera:
    """Inverse of :func:`camera_to_file`."""
    return cam.with_rotation(frame.rotation_from_file(cam.R))


def finite_json(obj):
    """``obj`` with every non-finite float replaced by None, for logs whose losses may have diverged: strict
    JSON has no NaN, and a NaN written literally breaks readers."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def _row_finite(*tensors: torch.Tensor | None) -> torch.Tensor:
    """(N,) whether every entry of row n of every tensor is finite (tensors of shape (N, ...))."""
    ok = None
    for x in tensors:
        if x is None:
            continue
        f = torch.isfinite(x.detach()).reshape(x.shape[0], -1).all(1)
        ok = f if ok is None else ok & f
    return ok


def _cell_finite(mp) -> torch.Tensor:
    """(N, K) whether hypothesis k of instance n is finite (camera and weight)."""
    return (torch.isfinite(mp.s) & torch.isfinite(mp.t).all(-1) & torch.isfinite(mp.q).all(-1)
            & torch.isfinite(mp.weights))


class FiniteTracker:
    """The last finite value of every instance's state, kept round by round (``on_round``), so that a row that
    turns non-finite late in a fit rolls back to where it last was instead of to the mean."""

    def __init__(self):
        self.model: dict | None = None
        self.instances: dict | None = None
        self.multiplex: dict | None = None

    @torch.no_grad()
    def __call__(self, state) -> None:
        mt = state.model.tensors()
        if all(bool(torch.isfinite(x).all()) for x in mt.values()):
            self.model = {k: x.detach().clone() for k, x in mt.items()}
        self.instances = self._update(self.instances, state.instances.tensors(), _row_finite)
        self.multiplex = self._update(self.multiplex, state.multiplex.tensors(), lambda *xs: _cell_finite(state.multiplex))

    @staticmethod
    def _update(kept: dict | None, now: dict, finite) -> dict:
        ok = finite(*now.values())
        if kept is None or any(kept[k].shape != x.shape for k, x in now.items() if k in kept) or set(kept) != set(now):
            # first round, or the hypotheses were pruned: the rows start over (non-finite ones stay so)
            return {k: x.detach().clone() for k, x in now.items()}
        for k, x in now.items():
            kept[k][ok] = x.detach()[ok]
        return kept


@torch.no_grad()
def template_free_tensor(template, state) -> torch.Tensor:
    """The template's free vertices (the mean shape's rest value) as a tensor like the state's mean shape."""
    mean = state.model.mean
    return torch.as_tensor(template.free_verts(), dtype=mean.dtype, device=mean.device)


def roll_back_non_finite(state, template_free: torch.Tensor, ids: list[str], last: FiniteTracker | None = None) -> dict:
    """Make ``state`` finite in place before anything is written, and say what was replaced.

    A non-finite shared tensor goes back to its last finite value (``last``), or to the template (mean shape),
    zero modes and a grey mean texture. A non-finite instance (codes, residual) goes back to its last finite row or
    to the mean (zeros); a non-finite hypothesis to its last finite value, or else a copy of the instance's best
    finite hypothesis with weight 0, or else the instance's nominal camera (identity rotation, the collection's
    median scale). Non-finite losses become the largest finite one.

    Returns:
        {"model": [tensor names], "instances": [ids], "hypotheses": count}; empty lists and 0 when all was finite.
    """
    report = {"model": [], "instances": [], "hypotheses": 0}
    model = state.model
    for name, x in model.tensors().items():
        if bool(torch.isfinite(x).all()):
            continue
        report["model"].append(name)
        kept = None if last is None or last.model is None else last.model.get(name)
        if kept is not None and kept.shape == x.shape:
            x.copy_(kept)
        elif name == "mean":
            x.copy_(template_free.to(x))
        elif name == "tex_mean":
            x.zero_()  # logit 0: grey
        else:  # a basis: the broken modes are dropped (zero), the finite ones kept
            bad = ~_row_finite(x)
            x[bad] = 0.0
    inst = state.instances
    ok = _row_finite(*inst.tensors().values())
    if not bool(ok.all()):
        bad = ~ok
        kept = None if last is None else last.instances
        for name, x in inst.tensors().items():
            k = None if kept is None else kept.get(name)
            if k is not None and k.shape == x.shape:
                fill = k[bad].clone()
                fill[~torch.isfinite(fill)] = 0.0
                x[bad] = fill
            elif name == "tex_free":
                x[bad] = model.tex_mean.to(x)
            else:
                x[bad] = 0.0
        report["instances"] = [ids[i] for i in torch.nonzero(bad).flatten().tolist()]
    mp = state.multiplex
    cell = _cell_finite(mp)
    if not bool(cell.all()):
        report["hypotheses"] = int((~cell).sum())
        kept = None if last is None else last.multiplex
        if kept is not None and all(kept[k].shape == getattr(mp, k).shape for k in ("s", "t", "q", "weights")):
            kcell = (torch.isfinite(kept["s"]) & torch.isfinite(kept["t"]).all(-1) & torch.isfinite(kept["q"]).all(-1)
                     & torch.isfinite(kept["weights"]))
            use = ~cell & kcell
            for k in ("s", "t", "q", "weights"):
                getattr(mp, k)[use] = kept[k][use]
            cell = _cell_finite(mp)
        s_fallback = float(mp.s[cell].median()) if bool(cell.any()) else 1.0
        for n in torch.nonzero(~cell.all(1)).flatten().tolist():
            good = torch.nonzero(cell[n]).flatten()
            for k in torch.nonzero(~cell[n]).flatten().tolist():
                if len(good):
                    b = int(good[mp.weights[n, good].argmax()])
                    mp.s[n, k], mp.t[n, k], mp.q[n, k] = mp.s[n, b], mp.t[n, b], mp.q[n, b]
                else:
                    mp.s[n, k], mp.t[n, k] = s_fallback, 0.0
                    mp.q[n, k] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=mp.q.dtype)
                mp.weights[n, k] = 0.0
            w = mp.weights[n].clamp_min(0)
            mp.weights[n] = w / w.sum() if float(w.sum()) > 0 else torch.full_like(w, 1.0 / mp.k)
        mp.q /= mp.q.norm(dim=-1, keepdim=True)
    for name in ("mask_loss", "pixel_loss"):
        x = getattr(mp, name)
        fin = torch.isfinite(x)
        if not bool(fin.all()):
            x[~fin] = float(x[fin].max()) if bool(fin.any()) else 1.0
    if report["model"] or report["instances"] or report["hypotheses"]:
        log.warning("non-finite state rolled back before writing: shared %s, %d instances %s, %d hypotheses",
                    report["model"] or "none", len(report["instances"]), report["instances"][:5],
                    report["hypotheses"])
    return report


def write_run(out: Path, template, crops: list, state, ids: list[str], config, skipped,
              write_instances: bool = True, last_finite: FiniteTracker | None = None,
              textures: torch.Tensor | None = None) -> dict:
    """Write the RUN folder described in the module docstring.

    Args:
        template: the fitted :class:`~deformable.template.Template`.
        crops: each instance's crop of its original image (``PreparedBatch.crops``), in the order of ``ids``.
        state: the :class:`~fitter.optimize.FitState` of those instances.
        textures: (N, 3, H, W) the instances' written textures in [0, 1] (baked, :mod:`fitter.bake`), or None:
            the low-rank textures of the state. A non-finite one is replaced by its low-rank texture.
    Returns:
        What :func:`roll_back_non_finite` replaced (``last_finite``: the fit's :class:`FiniteTracker`).
    """
    out = Path(out)
    (out / "model").mkdir(parents=True, exist_ok=True)
    rolled_back = roll_back_non_finite(state, template_free_tensor(template, state), ids, last_finite)
    mp, model = state.multiplex, state.model
    frame = config.template_frame
    cams = [[camera_to_file(c, frame) for c in row] for row in pixel_cameras(state, crops, config.focal)]
    to_file = frame.points_to_file
    best = mp.best().cpu().numpy()
    write_cameras_json(out / "cameras.json", {i: cams[n][best[n]] for n, i in enumerate(ids)})
    multiplex = {
        i: [dict(cams[n][k].to_json(), weight=float(mp.weights[n, k]), mask_loss=float(mp.mask_loss[n, k]),
                 pixel_loss=float(mp.pixel_loss[n, k])) for k in range(mp.k)]
        for n, i in enumerate(ids)
    }
    atomic.write_json(out / "multiplex.json", multiplex)
    faces = template.faces
    sphere = template.sphere
    # Everything in RUN is in the normalised template frame (centred, scaled, symmetrised): model/template.obj
    save_obj(out / "model" / "template.obj", to_file(template.verts), faces, sphere=sphere)
    mean_full = template.symmetry.to_full(model.mean.detach()[None])[0].cpu().numpy()
    save_obj(out / "model" / "mean.obj", to_file(mean_full), faces,
             texture=_mean_texture(model), sphere=sphere)
    inst = state.instances
    sym = template.symmetry
    arrays = dict(
        ids=np.array(ids), faces=faces, template_verts=template.verts, sphere=sphere,
        template_scale=template.scale, template_centre=getattr(template, "centre", np.zeros(3)),
        sym_plane=sym.plane, sym_left=sym.left, sym_right=sym.right, sym_axis=sym.axis,
        mean=model.mean.detach().cpu().numpy(), basis=model.basis[:model.n_active].detach().cpu().numpy(),
        coef=inst.coef[:, :model.n_active].cpu().numpy(), residual=inst.residual.cpu().numpy(),
        tex_mean=model.tex_mean.detach().cpu().numpy(), tex_basis=model.tex_basis.detach().cpu().numpy(),
        tex_code=inst.tex_code.cpu().numpy(), frame_rotation=frame.rotation,
    )
    if model.ambient is not None:
        arrays["ambient"] = model.ambient.detach().cpu().numpy()
    if inst.stretch is not None:
        arrays["stretch"] = inst.stretch.cpu().numpy()
    if inst.asym is not None:
        arrays["asym"] = inst.asym[:, :model.n_active].cpu().numpy()
    atomic.atomic_write(out / "model" / "model.npz", lambda f: np.savez_compressed(f, **arrays))
    write_template_json(out, template, frame)
    if write_instances:
        (out / "instances").mkdir(exist_ok=True)
        for r, verts, uv in iter_instance_meshes(template, state):
            if textures is not None and bool(torch.isfinite(textures[r]).all()):
                uv = textures[r]
            save_obj(out / "instances" / f"{ids[r]}.obj", to_file(verts.cpu().numpy()), faces,
                     texture=uv.permute(1, 2, 0).cpu().numpy(), sphere=sphere)
    atomic.write_json(out / "config.json", config.to_json(), indent=2)
    atomic.write_text(out / "log.jsonl", "".join(json.dumps(finite_json(e)) + "\n" for e in state.history))
    atomic.write_json(out / "restarts.json", finite_json(state.restarts), indent=1)
    atomic.write_json(out / "skipped.json", [{"id": a, "reason": b} for a, b in skipped], indent=1)
    return rolled_back


def _mean_texture(model) -> np.ndarray:
    """(H, W, 3) the category's mean UV texture in [0, 1] (all codes zero)."""
    code = model.tex_basis.new_zeros(1, model.tex_basis.shape[0])
    return instance_textures(model.tex_mean.detach(), model.tex_basis.detach(), code)[0].permute(1, 2, 0).cpu().numpy()


def load_run_model(run_dir: str | Path, device="cpu"):
    """The learned morphable model of a RUN and its per-instance codes (the one reader of ``model/model.npz``'s
    model arrays; :func:`load_run_template` reads its template).

    Returns:
        (model, ids, instances): a :class:`~fitter.model.MorphableModel` with ``n_active`` modes, the fitted ids,
        and their :class:`~fitter.model.InstanceState` (float32 on ``device``).
    Raises:
        FileNotFoundError when the file is missing, KeyError when it lacks an array, ValueError when the arrays
        disagree; each message names the file.
    """
    path = Path(run_dir) / "model" / "model.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    with np.load(path) as z:
        missing = [k for k in ("ids", "mean", "basis", "coef", "residual", "tex_mean", "tex_basis", "tex_code")
                   if k not in z.files]
        if missing:
            raise KeyError(f"{path}: lacks {', '.join(missing)}")
        t = lambda k: torch.as_tensor(z[k], dtype=torch.float32, device=device)  # noqa: E731
        ids = [str(i) for i in z["ids"]]
        basis, coef = t("basis"), t("coef")
        model = MorphableModel(mean=t("mean"), basis=basis, n_active=basis.shape[0], tex_mean=t("tex_mean"),
                               tex_basis=t("tex_basis"), ambient=t("ambient") if "ambient" in z.files else None)
        inst = InstanceState(coef=coef, residual=t("residual"), tex_code=t("tex_code"),
                             stretch=t("stretch") if "stretch" in z.files else None,
                             asym=t("asym") if "asym" in z.files else None)
    if coef.dim() != 2 or coef.shape != (len(ids), basis.shape[0]):
        raise ValueError(f"{path}: coefficients {tuple(coef.shape)} for {len(ids)} ids and {basis.shape[0]} modes")
    return model, ids, inst


def load_run_template(run_dir: str | Path):
    """The (homogenised, symmetrised) template a RUN was fitted with, rebuilt from ``model/model.npz``."""
    z = np.load(Path(run_dir) / "model" / "model.npz")
    verts = z["template_verts"]
    sym = Symmetry(axis=int(z["sym_axis"]), n_verts=len(verts), plane=z["sym_plane"], left=z["sym_left"],
                   right=z["sym_right"])
    return Template(verts=verts, faces=z["faces"], symmetry=sym, sphere=z["sphere"],
                    source=str(Path(run_dir) / "model" / "model.npz"), homogenised=False, scale=1.0)


def load_run_frame(run_dir: str | Path) -> TemplateFrame:
    """The template file's frame a RUN was fitted in (``config.json``'s ``up`` / ``forward``; cmfit's own frame
    for a RUN without them)."""
    path = Path(run_dir) / "config.json"
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError):
        return TemplateFrame()
    try:
        return TemplateFrame.from_json(cfg if isinstance(cfg, dict) else None)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def write_template_json(out: Path, template, frame) -> None:
    """``out/template.json``: the template's source, frame, how it was made from the file (homogenised, notes)
    and its placement (``scale``, ``centre``: how the meshes written beside it map to the file's units)."""
    wrap = template.shrinkwrap
    atomic.write_json(Path(out) / "template.json", {
        "source": template.source, "frame": frame.to_json(), "homogenised": bool(template.homogenised),
        "vertices": template.n_verts, "faces": template.n_faces, "scale": float(template.scale),
        "centre": [float(c) for c in template.centre],
        "shrink_wrap": None if wrap is None else {
            "mean_dist": wrap.mean_dist, "max_dist": wrap.max_dist, "mean_dist_back": wrap.mean_dist_back,
            "max_dist_back": wrap.max_dist_back, "area_cv": wrap.area_cv},
        "notes": list(template.notes),
        "outputs_at": "working mesh" + (" (the file's mesh is not kept: see notes)" if template.homogenised else "")},
        indent=1)


def load_run_placement(run_dir: str | Path) -> tuple[float, np.ndarray] | None:
    """``(scale, centre)`` from ``RUN/template.json``: the RUN's meshes are in the file's frame but in the template's
    units about its centre, ``v = scale * (x - R^T centre)`` for a point ``x`` of the template file (``R`` the
    frame's rotation, ``centre`` in cmfit's axes). None for a RUN without them."""
    meta = read_run_json(run_dir, "template.json")
    try:
        scale, centre = float(meta["scale"]), np.asarray(meta["centre"], dtype=np.float64).reshape(3)
    except (ValueError, KeyError, TypeError):
        return None
    if not (np.isfinite(scale) and scale > 0 and np.all(np.isfinite(centre))):
        return None
    return scale, centre


def read_run_cameras(run_dir: str | Path, frame: str = "model") -> dict[str, PixelCamera]:
    """``RUN/cameras.json``, in the model's frame (``"model"``: cmfit's, what ``model.npz`` is in) or as written
    (``"file"``: the template file's frame).

    Raises:
        fitter.inputs.collection.CollectionError naming the file when it is missing or malformed.
    """
    if frame not in ("model", "file"):
        raise ValueError(f"frame must be 'model' or 'file', got {frame!r}")
    cams = read_cameras_json(Path(run_dir) / "cameras.json")
    if frame == "file":
        return cams
    tf = load_run_frame(run_dir)
    return {i: camera_from_file(c, tf) for i, c in cams.items()}


def write_file_meshes(out: Path, template, state, ids: list[str], config, write_instances: bool = True) -> dict | None:
    """The template file's own mesh, deformed as each fit: ``model/mean_file.obj`` and ``instances_file/<id>.obj``.

    The fit works on a mesh of bounded size (a dense or open file is replaced by its shrink-wrap,
    :func:`deformable.template.load_template`). Here every vertex of the file's mesh is bound to the working mesh
    (:mod:`deformable.transfer`) and carried by the mean shape and each instance's shape, in the same frame and
    scale as the RUN's other meshes, textured through the interpolated UV sphere points. ``template.json`` records
    it under ``file_meshes``.

    Returns:
        What was written (vertex and face counts, the largest offset of a file vertex from the working surface in
        template units), or None when the template is the file's mesh itself (nothing to carry).
    """
    out = Path(out)
    if not template.homogenised:
        log.info("file meshes: the template is the file's mesh itself; model/mean.obj and instances/ are it")
        return None
    frame = config.template_frame
    v_file, f_file = load_mesh(template.source)
    points = template.points_from_file(v_file)
    faces = template.faces
    binding = bind_to_surface(points, template.verts, faces)
    sphere = interpolate(binding, template.sphere, faces)
    sphere /= np.maximum(np.linalg.norm(sphere, axis=1, keepdims=True), 1e-12)
    to_file = frame.points_to_file
    model = state.model
    mean_full = template.symmetry.to_full(model.mean.detach()[None])[0].cpu().double().numpy()
    save_obj(out / "model" / "mean_file.obj", to_file(transfer(binding, mean_full, faces)), f_file,
             texture=_mean_texture(model), sphere=sphere)
    if write_instances:
        for r, verts, uv in iter_instance_meshes(template, state):
            save_obj(out / "instances_file" / f"{ids[r]}.obj",
                     to_file(transfer(binding, verts.cpu().double().numpy(), faces)), f_file,
                     texture=uv.permute(1, 2, 0).cpu().numpy(), sphere=sphere)
    info = {"vertices": int(len(v_file)), "faces": int(len(f_file)), "instances": bool(write_instances),
            "max_offset": float(np.linalg.norm(binding.offset, axis=1).max())}
    meta = json.loads((out / "template.json").read_text())
    meta["file_meshes"] = info
    meta["outputs_at"] = "working mesh, and the file's mesh carried by each fit (model/mean_file.obj, instances_file/)"
    atomic.write_json(out / "template.json", meta, indent=1)
    return info


# ----------------------------------------------------------------------------------------------------------------
# Reading the RUN folder
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class RunFiles:
    """What a RUN folder holds, each None when absent or unreadable (the reason is in ``notes``).

    Attributes:
        run_dir: the folder.
        cameras: id -> best camera (pixel camera of the original image).
        multiplex: id -> hypotheses ``{"R", "s", "t", "weight", "mask_loss", "pixel_loss"}``.
        log: one dict per round from ``log.jsonl``.
        metrics, summary, config, template: the JSON objects (``template.json``: the template's source and notes).
        restarts: the restart events; skipped: the skipped instances.
        notes: human-readable problems found while reading.
    """

    run_dir: Path
    cameras: dict[str, PixelCamera] | None = None
    multiplex: dict[str, list[dict]] | None = None
    log: list[dict] | None = None
    metrics: dict | None = None
    summary: dict | None = None
    config: dict | None = None
    template: dict | None = None
    restarts: list | None = None
    skipped: list | None = None
    notes: list[str] = field(default_factory=list)


def read_run_json(run_dir: str | Path, name: str, kind: type | tuple = dict, notes: list[str] | None = None) -> Any:
    """One JSON file of a RUN folder, or None when it is missing, unreadable or not of ``kind`` (the reason then
    appended to ``notes``): for a reader that needs one file, where :func:`read_run_files` reads them all."""
    path = Path(run_dir) / name
    notes = [] if notes is None else notes
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        notes.append(f"{path.name}: unreadable ({e})")
        return None
    if not isinstance(data, kind):
        notes.append(f"{path.name}: unexpected content ({type(data).__name__})")
        return None
    return data


def read_run_edge_stretch(run_dir: str | Path, ids: list[str]) -> dict[str, np.ndarray]:
    """Each instance mesh's edge stretch from the RUN's fitted template (:func:`fitter.results.metrics.edge_stretch`:
    a spike shows as a few ratios of several).

    Returns:
        id -> (E,) ratios, for the ids of ``ids`` whose ``instances/<id>.obj`` exists; empty where the RUN wrote no
        meshes (no ``model/template.obj``).
    """
    from fitter.results.metrics import edge_stretch

    run = Path(run_dir)
    if not (run / "model" / "template.obj").is_file():
        return {}
    rest = load_mesh(run / "model" / "template.obj")[0]
    out = {}
    for i in ids:
        if (run / "instances" / f"{i}.obj").is_file():
            verts, faces = load_mesh(run / "instances" / f"{i}.obj")[:2]
            out[i] = edge_stretch(verts, faces, rest)
    return out


def read_run_files(run_dir: str | Path) -> RunFiles:
    """Read the JSON files of a RUN folder without failing on missing or malformed ones."""

    run = Path(run_dir)
    rf = RunFiles(run_dir=run)
    if (run / "cameras.json").is_file():
        try:
            rf.cameras = read_cameras_json(run / "cameras.json")
        except CollectionError as e:
            rf.notes.append(str(e))
    else:
        rf.notes.append("cameras.json: missing (no best cameras)")
    mp = read_run_json(run, "multiplex.json", dict, rf.notes)
    if mp is not None:
        good = {}
        for k, hyps in mp.items():
            if isinstance(hyps, list) and all(isinstance(h, dict) and "R" in h for h in hyps) and hyps:
                good[str(k)] = hyps
        if len(good) < len(mp):
            rf.notes.append(f"multiplex.json: {len(mp) - len(good)} malformed entries ignored")
        rf.multiplex = good
    else:
        rf.notes.append("multiplex.json: missing or unreadable (no multiplex scatter)")
    if (run / "log.jsonl").is_file():
        rows, bad = [], 0
        for line in (run / "log.jsonl").read_text().splitlines():
            if not line.strip():
                continue
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                continue
            if isinstance(e, dict):
                rows.append(e)
        if bad:
            rf.notes.append(f"log.jsonl: {bad} unreadable lines ignored")
        rf.log = rows
    else:
        rf.notes.append("log.jsonl: missing (no loss curves)")
    rf.metrics = read_run_json(run, "metrics.json", dict, rf.notes)
    rf.summary = read_run_json(run, "summary.json", dict, rf.notes)
    rf.config = read_run_json(run, "config.json", dict, rf.notes)
    rf.template = read_run_json(run, "template.json", dict, rf.notes)
    rf.restarts = read_run_json(run, "restarts.json", list, rf.notes)
    rf.skipped = read_run_json(run, "skipped.json", list, rf.notes)
    return rf
