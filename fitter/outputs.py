"""What a fit RUN folder holds, written from a :class:`~fitter.optimize.FitState` (the documented interface).

    RUN/cameras.json          best camera per instance (pixel cameras of the original image, deformable.cameras)
    RUN/multiplex.json        every hypothesis per instance with its softmin weight and losses
    RUN/model/template.obj    the template as fitted: centred, scaled and symmetrised (the frame of every mesh here)
    RUN/model/mean.obj|.png   the mean shape with the mean texture
    RUN/model/model.npz       mean shape, basis, coefficients, residuals, texture mean/basis/codes, symmetry
    RUN/instances/<id>.obj    each fitted instance (template frame) with its texture <id>.png
    RUN/template.json         the template: its file, frame (up / forward), whether it was homogenised, and notes
    RUN/config.json, RUN/log.jsonl (one line per round), RUN/restarts.json, RUN/skipped.json
    RUN/checkpoint.pt         resumable state (written atomically after every round)

Projecting ``instances/<id>.obj`` with ``cameras.json[id]`` reproduces the fitted silhouette in the original image.

Frames: the cameras (``cameras.json``, ``multiplex.json``) and meshes (``*.obj``) are in the axes of the template
*file's* frame (``config.json``'s ``up`` / ``forward``, :mod:`deformable.frame`), centred and scaled as the fitted
template, so they compare directly with a user's ground truth. ``model/model.npz`` holds the model in cmfit's own
frame (z up, -y forward), which the amortisation and the report work in; :func:`read_run_cameras` gives the
cameras in either frame.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from deformable.cameras import PixelCamera
from deformable.frame import TemplateFrame
from deformable.io import save_obj
from fitter.collection import read_cameras_json, write_cameras_json
from fitter.model import instance_shapes, instance_textures

__all__ = ["save_checkpoint", "load_checkpoint", "instance_meshes", "pixel_cameras", "write_run", "load_run_model",
           "load_run_template", "load_run_frame", "read_run_cameras", "camera_to_file", "camera_from_file"]


def _atomic_write_bytes(path: Path, writer) -> None:
    tmp = path.with_name(path.name + ".tmp")
    writer(tmp)
    os.replace(tmp, path)


def save_checkpoint(path: Path, state, config, ids: list[str]) -> None:
    """Atomically write everything needed to resume (a kill mid-write leaves the previous checkpoint)."""
    payload = {
        "round": state.round, "config": config.to_json(), "ids": list(ids),
        "model": state.model.tensors(), "n_active": state.model.n_active,
        "instances": state.instances.tensors(), "multiplex": state.multiplex.tensors(),
        "history": state.history, "restarts": state.restarts, "optim": state.optim,
        "rng": torch.get_rng_state(),
    }
    _atomic_write_bytes(Path(path), lambda p: torch.save(payload, p))


def load_checkpoint(path: Path, config, ids: list[str], device="cpu"):
    """The FitState saved by :func:`save_checkpoint`; refuses a checkpoint of another config or collection."""
    from fitter.model import InstanceState, MorphableModel
    from fitter.multiplex import Multiplex
    from fitter.optimize import FitState
    d = torch.load(path, map_location=device, weights_only=False)
    if d["ids"] != list(ids):
        raise ValueError(f"{path}: checkpoint was made for other instances; remove it or fit into another --out")
    saved = dict(d["config"])
    now = config.to_json()
    diff = sorted(k for k in now if k != "rounds" and json.dumps(saved.get(k)) != json.dumps(now[k]))
    if diff:
        raise ValueError(f"{path}: checkpoint was made with other settings ({', '.join(diff)}); "
                         "resume with the same options or fit into another --out")
    m = d["model"]
    model = MorphableModel(m["mean"], m["basis"], d["n_active"], m["tex_mean"], m["tex_basis"])
    inst = InstanceState(**d["instances"])
    mp = Multiplex(**d["multiplex"])
    torch.set_rng_state(d["rng"])
    return FitState(round=d["round"], model=model, instances=inst, multiplex=mp, history=d["history"],
                    restarts=d["restarts"], optim=d["optim"])


@torch.no_grad()
def instance_meshes(fitter, state, rows: torch.Tensor | None = None):
    """Full vertices (B, V, 3) and UV textures (B, 3, H, W) of instances."""
    model, inst = state.model, state.instances
    if rows is None:
        rows = torch.arange(inst.coef.shape[0], device=inst.coef.device)
    nA = model.n_active
    free = instance_shapes(model.mean, model.basis[:nA], inst.coef[rows, :nA], inst.residual[rows])
    tex_free = None if inst.tex_free is None else inst.tex_free[rows]
    uv = instance_textures(model.tex_mean, model.tex_basis, inst.tex_code[rows], tex_free)
    return fitter.full_verts(free), uv


def pixel_cameras(state, crops) -> list[list]:
    """Every hypothesis of every instance as a PixelCamera of the original image: [instance][hypothesis]."""
    mp = state.multiplex
    s, t, q = mp.s.cpu().double().numpy(), mp.t.cpu().double().numpy(), mp.q.cpu().double().numpy()
    return [[crops[i].camera_from_ndc(s[i, k], t[i, k], q[i, k]) for k in range(mp.k)] for i in range(mp.n)]


def camera_to_file(cam: PixelCamera, frame: TemplateFrame) -> PixelCamera:
    """A camera on cmfit-frame points as the same camera on the template file's frame."""
    return PixelCamera(frame.rotation_to_file(cam.R), cam.s, cam.t)


def camera_from_file(cam: PixelCamera, frame: TemplateFrame) -> PixelCamera:
    """Inverse of :func:`camera_to_file`."""
    return PixelCamera(frame.rotation_from_file(cam.R), cam.s, cam.t)


def write_run(out: Path, fitter, state, ids: list[str], config, skipped, write_instances: bool = True) -> None:
    """Write the RUN folder described in the module docstring."""
    out = Path(out)
    (out / "model").mkdir(parents=True, exist_ok=True)
    mp, model = state.multiplex, state.model
    frame = config.template_frame
    cams = [[camera_to_file(c, frame) for c in row] for row in pixel_cameras(state, fitter.data.crops)]
    to_file = frame.points_to_file
    best = mp.best().cpu().numpy()
    write_cameras_json(out / "cameras.json", {i: cams[n][best[n]] for n, i in enumerate(ids)})
    multiplex = {
        i: [dict(cams[n][k].to_json(), weight=float(mp.weights[n, k]), mask_loss=float(mp.mask_loss[n, k]),
                 pixel_loss=float(mp.pixel_loss[n, k])) for k in range(mp.k)]
        for n, i in enumerate(ids)
    }
    (out / "multiplex.json").write_text(json.dumps(multiplex))
    faces = fitter.template.faces
    sphere = fitter.template.sphere
    # Everything in RUN is in the normalised template frame (centred, scaled, symmetrised): model/template.obj
    save_obj(out / "model" / "template.obj", to_file(fitter.template.verts), faces, sphere=sphere)
    mean_full = fitter.full_verts(model.mean.detach()[None])[0].cpu().numpy()
    save_obj(out / "model" / "mean.obj", to_file(mean_full), faces,
             texture=torch.sigmoid(model.tex_mean.detach()).permute(1, 2, 0).cpu().numpy(), sphere=sphere)
    inst = state.instances
    np.savez_compressed(
        out / "model" / "model.npz",
        ids=np.array(ids), faces=faces, template_verts=fitter.template.verts, sphere=sphere,
        template_scale=fitter.template.scale, template_centre=getattr(fitter.template, "centre", np.zeros(3)),
        sym_plane=fitter.sym.plane, sym_left=fitter.sym.left, sym_right=fitter.sym.right, sym_axis=fitter.sym.axis,
        mean=model.mean.detach().cpu().numpy(), basis=model.basis[:model.n_active].detach().cpu().numpy(),
        coef=inst.coef[:, :model.n_active].cpu().numpy(), residual=inst.residual.cpu().numpy(),
        tex_mean=model.tex_mean.detach().cpu().numpy(), tex_basis=model.tex_basis.detach().cpu().numpy(),
        tex_code=inst.tex_code.cpu().numpy(), frame_rotation=frame.rotation,
    )
    tmpl = fitter.template
    wrap = tmpl.shrinkwrap
    (out / "template.json").write_text(json.dumps({
        "source": tmpl.source, "frame": frame.to_json(), "homogenised": bool(tmpl.homogenised),
        "vertices": tmpl.n_verts, "faces": tmpl.n_faces, "scale": float(tmpl.scale),
        "centre": [float(c) for c in tmpl.centre],
        "shrink_wrap": None if wrap is None else {
            "mean_dist": wrap.mean_dist, "max_dist": wrap.max_dist, "mean_dist_back": wrap.mean_dist_back,
            "max_dist_back": wrap.max_dist_back, "area_cv": wrap.area_cv},
        "notes": list(tmpl.notes)}, indent=1))
    if write_instances:
        (out / "instances").mkdir(exist_ok=True)
        for start in range(0, len(ids), 64):
            rows = torch.arange(start, min(start + 64, len(ids)), device=inst.coef.device)
            verts, uv = instance_meshes(fitter, state, rows)
            for j, r in enumerate(rows.tolist()):
                save_obj(out / "instances" / f"{ids[r]}.obj", to_file(verts[j].cpu().numpy()), faces,
                         texture=uv[j].permute(1, 2, 0).cpu().numpy(), sphere=sphere)
    config.save(out / "config.json")
    with open(out / "log.jsonl", "w") as f:
        for e in state.history:
            f.write(json.dumps(e) + "\n")
    (out / "restarts.json").write_text(json.dumps(state.restarts, indent=1))
    (out / "skipped.json").write_text(json.dumps([{"id": a, "reason": b} for a, b in skipped], indent=1))


def load_run_model(run_dir: str | Path, device="cpu"):
    """The learned morphable model of a RUN and its per-instance codes.

    Returns:
        (model, ids, instances): a :class:`~fitter.model.MorphableModel` with ``n_active`` modes, the fitted ids,
        and their :class:`~fitter.model.InstanceState`.
    """
    from fitter.model import InstanceState, MorphableModel
    z = np.load(Path(run_dir) / "model" / "model.npz")
    t = lambda k: torch.as_tensor(z[k], dtype=torch.float32, device=device)  # noqa: E731
    basis = t("basis")
    model = MorphableModel(mean=t("mean"), basis=basis, n_active=basis.shape[0], tex_mean=t("tex_mean"),
                           tex_basis=t("tex_basis"))
    inst = InstanceState(coef=t("coef"), residual=t("residual"), tex_code=t("tex_code"))
    return model, [str(i) for i in z["ids"]], inst


def load_run_template(run_dir: str | Path):
    """The (homogenised, symmetrised) template a RUN was fitted with, rebuilt from ``model/model.npz``."""
    from deformable.symmetry import Symmetry
    from deformable.template import Template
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


def read_run_cameras(run_dir: str | Path, frame: str = "model") -> dict[str, PixelCamera]:
    """``RUN/cameras.json``, in the model's frame (``"model"``: cmfit's, what ``model.npz`` is in) or as written
    (``"file"``: the template file's frame).

    Raises:
        fitter.collection.CollectionError naming the file when it is missing or malformed.
    """
    if frame not in ("model", "file"):
        raise ValueError(f"frame must be 'model' or 'file', got {frame!r}")
    cams = read_cameras_json(Path(run_dir) / "cameras.json")
    if frame == "file":
        return cams
    tf = load_run_frame(run_dir)
    return {i: camera_from_file(c, tf) for i, c in cams.items()}
