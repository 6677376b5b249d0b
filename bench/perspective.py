#!/usr/bin/env python
"""How much a close-range photo's perspective costs a weak-perspective fit, and what ``--focal`` gives back (not a
test).

    OMP_NUM_THREADS=1 python bench/perspective.py --out /tmp/cmfit_perspective [--data ../shared/data]

The car template of ``bench/real_collections.py``'s ners_car (car_ners_642, reoriented) is rendered as a mask under
each of NeRS's ``camera_optimized`` cameras of the 8 ners_car photos, once in their own perspective (PyTorch3D
``FoVPerspectiveCameras``, 60-degree field of view: :func:`fitter.inputs.thirdparty.project_pytorch3d_fov`) and
once under the weak-perspective stand-ins ``cameras.json`` holds. Each mask collection is fitted mask-only with
the template held (no shape freedom: what is left is the projection) and configs/car.json's grid, without and
with the photos' focal length. Then the 8 photos themselves are fitted (configs/car.json, textured), with the
template held at the photographed car's proportions (``--proportions``: an Opel Adam is 3698 x 1720 x 1484 mm;
the template is 0.39 as wide and 0.29 as tall as it is long), again without and with the focal length. Prints
every photo's fitted (azimuth, elevation) against NeRS's and the rotation errors; ``--json`` writes them.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def render_masks(template: Path, collection: Path, annotations: Path, P: np.ndarray, out: Path,
                 perspective: bool) -> None:
    """Masks (and flat images) of the template under each camera of ``collection/cameras.json`` into ``out``."""
    import cv2
    import torch
    import trimesh

    from deformable.cameras import PixelCamera
    from deformable.rasterizer import soft_rasterize
    from fitter.inputs.thirdparty import project_pytorch3d_fov, read_ners_annotations

    mesh = trimesh.load(template, process=False)
    X = np.asarray(mesh.vertices, dtype=np.float64)
    faces = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long)
    anns = read_ners_annotations(annotations)
    cams = json.loads((collection / "cameras.json").read_text())
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    (out / "cameras.json").write_text(json.dumps(cams))
    for iid, c in cams.items():
        h, w = cv2.imread(str(collection / "images" / f"{iid}.jpg")).shape[:2]
        cam = PixelCamera.from_json(c)
        pts = cam.project(X)
        if perspective:
            a = anns[iid]["camera_optimized"]
            pts[:, :2] = project_pytorch3d_fov(X @ P, np.asarray(a["R"]), np.asarray(a["T"]), float(a["fov"]),
                                               h, w)[:, :2]
        S = max(h, w)
        ndc = np.concatenate((2.0 * pts[:, :2] / S - 1.0, 2.0 * pts[:, 2:] / S), axis=1)
        alpha = soft_rasterize(torch.as_tensor(ndc, dtype=torch.float32)[None], faces, S, sigma=1e-6).alpha[0]
        mask = (alpha.numpy()[:h, :w] > 0.5).astype(np.uint8) * 255
        image = np.full((h, w, 3), 200, np.uint8)
        image[mask > 0] = (40, 80, 160)
        cv2.imwrite(str(out / "masks" / f"{iid}.png"), mask)
        cv2.imwrite(str(out / "images" / f"{iid}.png"), image)


def focal_px(annotations: Path, collection: Path) -> float:
    """The photos' focal length in pixels (NeRS's field of view spans the shorter side; one for all photos)."""
    import cv2

    from fitter.inputs.thirdparty import fov_focal_px, read_ners_annotations

    anns = read_ners_annotations(annotations)
    fovs = {float(a["camera_optimized"]["fov"]) for a in anns.values()}
    if len(fovs) != 1:
        raise ValueError(f"expected one field of view for the collection, got {sorted(fovs)}")
    img = next((collection / "images").iterdir())
    h, w = cv2.imread(str(img)).shape[:2]
    return fov_focal_px(fovs.pop(), h, w)


def compare(collection: Path, run: Path) -> list[dict]:
    import torch

    from deformable.cameras import viewpoint_azel
    from fitter.inputs.collection import read_cameras_json
    from fitter.results.metrics import rotation_errors

    gt, pred = read_cameras_json(collection / "cameras.json"), read_cameras_json(run / "cameras.json")
    rows = []
    for i in sorted(pred):
        err = float(rotation_errors(pred[i].R[None], gt[i].R[None])[0])
        a = viewpoint_azel(torch.as_tensor(gt[i].quaternion)).tolist()
        b = viewpoint_azel(torch.as_tensor(pred[i].quaternion)).tolist()
        rows.append({"id": i, "ners_az_el": [round(v, 1) for v in a], "fitted_az_el": [round(v, 1) for v in b],
                     "error": round(err, 2)})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("/tmp/cmfit_perspective"))
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--json", type=Path, default=None, help="write the per-photo rows here")
    p.add_argument("--proportions", default="0.465,0.401", help="width / length, height / length of the "
                   "photographed car (default: an Opel Adam's)")
    args = p.parse_args(argv)

    import trimesh

    from bench.real_collections import CAR_AXES
    from fitter.config import FitConfig
    from fitter.inputs.thirdparty import frame_rotation, write_ners_collection, write_reoriented_mesh
    from fitter.run import fit_collection

    src = args.data / "collections" / "ners_car"
    for need in (src / "annotations_ners.json", args.data / "templates" / "car_ners_642.obj"):
        if not need.exists():
            raise SystemExit(f"error: {need} is missing (the third-party data folder, --data)")
    P = frame_rotation(*CAR_AXES)
    photos = args.out / "photos"
    write_ners_collection(src, photos, camera="camera_optimized", frame=P)
    template = write_reoriented_mesh(args.data / "templates" / "car_ners_642.obj", args.out / "car_reoriented.obj", P)
    focal = focal_px(src / "annotations_ners.json", photos)
    base = FitConfig.load(ROOT / "configs" / "car.json")
    base.texture, base.shape_code_round = False, 10 ** 6        # mask only, the template held: the projection left
    results = {"focal_px": focal}
    mesh = trimesh.load(template, process=False)
    ext = np.ptp(np.asarray(mesh.vertices), axis=0)           # cmfit's frame: x width, y length, z up
    w, h = (float(v) for v in args.proportions.split(","))
    stretch = np.array([w * ext[1] / ext[0], 1.0, h * ext[1] / ext[2]])
    stretched = args.out / "car_stretched.obj"
    trimesh.Trimesh(np.asarray(mesh.vertices) * stretch, mesh.faces, process=False).export(stretched)
    results["stretch"] = stretch.tolist()
    photo_cfg = FitConfig.load(ROOT / "configs" / "car.json")
    photo_cfg.shape_code_round = 10 ** 6
    cases = [(f"{m} masks", args.out / f"{m}_masks", base, template, m) for m in ("perspective", "weak")]
    cases.append(("photos, template at the car's proportions", photos, photo_cfg, stretched, None))
    for name, col, cfg0, tmpl, masks in cases:
        if masks is not None:
            render_masks(template, photos, src / "annotations_ners.json", P, col, perspective=masks == "perspective")
        for fit in ("weak", "focal"):
            cfg = FitConfig.from_json({**cfg0.to_json(), "focal": focal if fit == "focal" else None})
            run = args.out / f"{col.name}_{fit}_fit"
            fit_collection(col, run, cfg, template=tmpl, progress=False, report=False, write_instances=False)
            rows = compare(col, run)
            err = np.array([r["error"] for r in rows])
            results[f"{name}, {fit} fit"] = {"mean": float(err.mean()), "median": float(np.median(err)),
                                              "photos": rows}
            print(f"{name}, {fit} fit: mean {err.mean():.2f} / median {np.median(err):.2f} degrees; "
                  f"within 5: {int((err < 5).sum())} of {len(err)}")
            for r in rows:
                print(f"  {r['id'][:18]:18s} NeRS ({r['ners_az_el'][0]:7.1f}, {r['ners_az_el'][1]:5.1f})  fitted "
                      f"({r['fitted_az_el'][0]:7.1f}, {r['fitted_az_el'][1]:5.1f})  {r['error']:6.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
