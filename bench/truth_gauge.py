"""How well the category suite's true cameras are defined (not a test): the rigid part of each generated instance.

The generator deforms every instance of a suite collection (parts scaled, necks and legs bent, small asymmetric
poses) and then renders it under its camera. A deformation with a net rotation relative to the template moves
the instance's silhouette as a turn of that camera would, so a fitter that explains it by the camera is not wrong
by that much. For every instance this measures the rotation ``Q`` of the area-weighted similarity Procrustes fit
from ``template.obj`` to ``gt/<id>.obj`` (same vertices and faces; ``gt ~ c Q template + t``). It prints its
angle (the truth's ambiguity), and for a finished RUN the fitted cameras' errors against the true cameras ``R``
and against the rigidly corrected ones ``R Q`` (both in the template file's frame).

    .venv/bin/python bench/truth_gauge.py WORK/full bird car --runs    # WORK: a bench/categories.py --work folder
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import geodesic_deg  # noqa: E402
from fitter.inputs.thirdparty import nearest_rotation  # noqa: E402


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) faces of a triangle OBJ, in the file's order (no merging or splitting at seams)."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(x.split("/")[0]) - 1 for x in line.split()[1:4]])
    return np.asarray(verts), np.asarray(faces, dtype=np.int64)


def vertex_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) a third of the area of the faces around each vertex."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(verts))
    np.add.at(out, faces.ravel(), np.repeat(area / 3.0, 3))
    return out


def rigid_rotation(X: np.ndarray, Y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation ``Q`` of the weighted similarity fit ``Y ~ c Q X + t`` (Kabsch; scale does not change it).

    Args:
        X, Y: (V, 3) corresponding points; w: (V,) non-negative weights.
    """
    w = w / w.sum()
    Xc, Yc = X - w @ X, Y - w @ Y
    return nearest_rotation((Yc * w[:, None]).T @ Xc)


def analyse(col: Path, run: Path | None) -> None:
    X, faces = read_obj(col / "template.obj")
    w = vertex_areas(X, faces)
    gt = json.loads((col / "cameras.json").read_text())
    fit = json.loads((run / "cameras.json").read_text()) if run is not None else {}
    ids = sorted(gt)
    Q = np.stack([rigid_rotation(X, read_obj(col / "gt" / f"{i}.obj")[0], w) for i in ids])
    angle = geodesic_deg(np.eye(3), Q)
    line = f"{col.name:10s} rigid part of the instances: mean {angle.mean():.2f}, median {np.median(angle):.2f}, " \
           f"p90 {np.percentile(angle, 90):.2f} degrees"
    fitted = [k for k, i in enumerate(ids) if i in fit]
    if fitted:
        R = np.stack([np.asarray(gt[ids[k]]["R"]) for k in fitted])
        F = np.stack([np.asarray(fit[ids[k]]["R"]) for k in fitted])
        raw, corrected = geodesic_deg(F, R), geodesic_deg(F, R @ Q[fitted])
        ok = raw < 45
        line += f" | fitted against R: median {np.median(raw):.2f}, mean within 45 {raw[ok].mean():.2f}; " \
                f"against R Q: median {np.median(corrected):.2f}, mean within 45 {corrected[ok].mean():.2f}"
    print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work mode folder (CATEGORY, CATEGORY_run)")
    ap.add_argument("categories", nargs="+")
    ap.add_argument("--runs", action="store_true", help="also score each CATEGORY_run's cameras against R and R Q")
    ap.add_argument("--suffix", default="_run", help="the RUN folder's suffix (_run_seed1 for seed 1)")
    a = ap.parse_args()
    for c in a.categories:
        analyse(a.work / c, a.work / f"{c}{a.suffix}" if a.runs else None)


if __name__ == "__main__":
    main()
