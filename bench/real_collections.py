#!/usr/bin/env python
"""Fit the real third-party collections of ../shared/data and report what worked (issue 3, closing note).

    OMP_NUM_THREADS=1 python bench/real_collections.py --which shoes10,ners_car,softras_car,cub_synthetic \\
        --out /tmp/cmfit_real [--config FILE] [--fast] [--data ../shared/data]

Each collection is turned into a folder-layout collection under OUT/<name>/collection (links to the originals or
files derived from them; nothing is copied into the repository), fitted into OUT/<name>/run with
:func:`fitter.run.fit_collection`, evaluated, and summarised in a table; everything goes to OUT/real_collections.json.

shoes10        10 product photos, no ground truth. Template: the genus-12 boot, reoriented into our frame and
               homogenised. Reports mask IoU and the fitted viewpoints (look at RUN/report.html).
ners_car       8 photos of one car. Template car_ners_642 reoriented (its file has z = length, y = up); car grid 8x1
               at 20 degrees. NeRS's camera_optimized estimates (PyTorch3D convention, converted, viewed along the
               ray through the car) are written as cameras.json: they live in the template's own frame, so
               absolute errors mean something; relative rotations between views and the aligned error too, with
               NeRS's camera_initial and camera_ots compared the same way as a yardstick.
softras_car    SoftRas's deformation-demo renders. NB: despite the folder name the object is an *airplane*
               (look at the renders), so the default template is csm_aeroplane_final.off (``--softras-template
               car`` uses the car). Full 8x5 grid (elevations -60..60). Relative rotation errors over all pairs of
               views and the absolute error after the best global alignment.
cub_synthetic  ``scripts/make_synthetic.py --n 60 --template bird_ucmr555.obj --cameras-from cub_sfm/anno_train.mat``:
               the fitter's own metrics (rotation errors, Wasserstein, entropy, IoU, shape error).

Why templates are reoriented: the multiplex grid turns azimuth about the object's +Z and the flip camera mirrors
x (deformable/cameras.py), so a template must have x = left-right and z = up.

``--fast`` uses the reduced development settings (init at 32 px, 6 rounds, final 64 px).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.config import FitConfig  # noqa: E402
from fitter.inputs.thirdparty import (  # noqa: E402
    align_rotations,
    frame_rotation,
    link_folder_collection,
    pixel_camera_from_pytorch3d,
    read_ners_annotations,
    relative_rotation_errors,
    rotation_from_pytorch3d,
    write_ners_collection,
    write_reoriented_mesh,
    write_softras_collection,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT / ".." / "shared" / "data"
COLLECTIONS = ("shoes10", "ners_car", "softras_car", "cub_synthetic")
FAST = dict(init_sizes=(32,), init_steps=(15,), coarse_size=32, size=64, rounds=6, prune_round=2)

# Template frames: (left-right, back, up) axes of each file (see fitter.inputs.thirdparty.frame_rotation)
BOOT_AXES = ("z", "-x", "y")   # boot_genus12: length x (toe +x, heel -x), up y, width z
CAR_AXES = ("x", "-z", "y")    # car_ners_642 (NeRS's frame): width x, up y, length z with the front at +z
SHAPENET_AXES = ("x", "z", "y")  # SoftRas's ShapeNet airplane: wingspan x, up y, tail towards +z

log = logging.getLogger("real_collections")


class Skip(Exception):
    """A collection that cannot be run (data absent); the message says what is missing."""


@dataclass
class Prepared:
    """A collection ready to fit."""

    collection: Path
    template: Path
    overrides: dict = field(default_factory=dict)
    config_file: Path | None = None  # the category's FitConfig file, used when --config is not given
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)  # whatever the analysis step needs


def _need(path: Path) -> Path:
    if not path.exists():
        raise Skip(f"data absent: {path}")
    return path


# ----------------------------------------------------------------------------------------------------------------
# Preparing each collection
# ----------------------------------------------------------------------------------------------------------------
def prepare_shoes10(data: Path, out: Path, args) -> Prepared:
    src = _need(data / "collections" / "shoes10")
    boot = _need(data / "templates" / "boot_genus12.obj")
    col = link_folder_collection(src, out / "collection")
    tmpl = write_reoriented_mesh(boot, out / "templates" / "boot_reoriented.obj", frame_rotation(*BOOT_AXES))
    return Prepared(col, tmpl, notes=[f"template {boot.name} reoriented (file axes left-right/back/up = "
                                      f"{'/'.join(BOOT_AXES)}) and homogenised by load_template"])


def prepare_ners_car(data: Path, out: Path, args) -> Prepared:
    src = _need(data / "collections" / "ners_car")
    car = _need(data / "templates" / "car_ners_642.obj")
    _need(src / "annotations_ners.json")
    P = frame_rotation(*CAR_AXES)
    ids = write_ners_collection(src, out / "collection", camera="camera_optimized", frame=P)
    tmpl = write_reoriented_mesh(car, out / "templates" / "car_reoriented.obj", P)
    return Prepared(out / "collection", tmpl, overrides={"grid": (8, 1), "elevation": 20.0},
                    config_file=ROOT / "configs" / "car.json",
                    notes=["cameras.json = NeRS camera_optimized (estimates, not ground truth), in the template frame",
                           f"{len(ids)} photos"],
                    extra={"P": P, "annotations": src / "annotations_ners.json"})


def prepare_softras_car(data: Path, out: Path, args) -> Prepared:
    src = _need(data / "collections" / "softras_car")
    _need(src / "source.npy")
    _need(src / "camera.npy")
    P = frame_rotation(*SHAPENET_AXES)
    ids = write_softras_collection(src / "source.npy", src / "camera.npy", out / "collection", frame=P,
                                   stride=args.softras_stride)
    notes = [f"{len(ids)} views (stride {args.softras_stride}); the renders show an airplane, not a car"]
    if args.softras_template == "car":
        car = _need(data / "templates" / "car_ners_642.obj")
        tmpl = write_reoriented_mesh(car, out / "templates" / "car_reoriented.obj", frame_rotation(*CAR_AXES))
        notes.append("template: car_ners_642 (reoriented) as asked, although the object is an airplane")
    else:
        tmpl = _need(data / "templates" / "csm_aeroplane_final.off")  # already x = wingspan, y = tail, z = up
        notes.append("template: csm_aeroplane_final.off (already in our frame)")
    return Prepared(out / "collection", tmpl, overrides={"grid": (8, 5), "elevation": None}, notes=notes,
                    extra={"P": P})


def prepare_cub_synthetic(data: Path, out: Path, args) -> Prepared:
    bird = _need(data / "templates" / "bird_ucmr555.obj")
    sfm = _need(data / "cub_sfm" / "anno_train.mat")
    col = out / "collection"
    if not (col / "cameras.json").is_file():
        cmd = [sys.executable, str(ROOT / "scripts" / "make_synthetic.py"), str(col), "--n", str(args.cub_n),
               "--template", str(bird), "--cameras-from", str(sfm)]
        print("  $ " + " ".join(cmd), flush=True)
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"make_synthetic.py failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
        print("  " + r.stdout.strip().splitlines()[-1], flush=True)
    return Prepared(col, col / "template.obj", notes=[f"{args.cub_n} instances, CUB SfM rotations, bird_ucmr555"])


PREPARE = {"shoes10": prepare_shoes10, "ners_car": prepare_ners_car, "softras_car": prepare_softras_car,
           "cub_synthetic": prepare_cub_synthetic}


# ----------------------------------------------------------------------------------------------------------------
# Analysis
# ----------------------------------------------------------------------------------------------------------------
def _read_run_rotations(run: Path, ids: list[str]) -> np.ndarray:
    cams = json.loads((run / "cameras.json").read_text())
    return np.stack([np.asarray(cams[i]["R"], dtype=np.float64) for i in ids])


def _multiplex_rotations(run: Path, ids: list[str]) -> list[np.ndarray]:
    mp = json.loads((run / "multiplex.json").read_text())
    return [np.stack([np.asarray(h["R"], dtype=np.float64) for h in mp[i]]) for i in ids]


def _azel(R: np.ndarray) -> np.ndarray:
    from fitter.results.metrics import azel_from_rotations

    return azel_from_rotations(R)


def _round(x, nd=2):
    if isinstance(x, dict):
        return {k: _round(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round(v, nd) for v in x]
    if isinstance(x, (float, np.floating)):
        return round(float(x), nd)
    if isinstance(x, np.ndarray):
        return _round(x.tolist(), nd)
    return x


def azel_errors(R_fit: np.ndarray, R_ref: np.ndarray) -> dict:
    """Viewing-sphere errors: median |azimuth| (wrapped) and |elevation| differences, and the elevation gain
    (least-squares slope of fitted on reference elevation; > 1 means elevations are exaggerated)."""
    a, b = _azel(R_fit), _azel(R_ref)
    daz = (a[:, 0] - b[:, 0] + 180.0) % 360.0 - 180.0
    gain = float(np.polyfit(b[:, 1], a[:, 1], 1)[0]) if np.ptp(b[:, 1]) > 20.0 else None
    return {"az_median": float(np.median(np.abs(daz))), "el_median": float(np.median(np.abs(a[:, 1] - b[:, 1]))),
            "el_bias": float(np.mean(a[:, 1] - b[:, 1])), "el_gain": gain}


def compare_rotations(R_fit: np.ndarray, R_ref: np.ndarray, hyps: list[np.ndarray] | None = None) -> dict:
    """Absolute (same frame), relative (frame free) and aligned errors of fitted against reference rotations."""
    from deformable.cameras import geodesic_deg

    rel = relative_rotation_errors(R_fit, R_ref)
    al = align_rotations(R_fit, R_ref, robust=True)
    out = {
        "absolute": {"mean": float(geodesic_deg(R_fit, R_ref).mean()),
                     "median": float(np.median(geodesic_deg(R_fit, R_ref)))},
        "relative_geodesic": rel["geodesic"], "relative_angle_diff": rel["angle_diff"],
        "relative_frac_below_15": rel["frac_below_15"], "relative_frac_below_30": rel["frac_below_30"],
        "n_pairs": rel["n_pairs"],
        "aligned": al.summary(), "alignment_angle_deg": float(geodesic_deg(al.Q, np.eye(3))),
        "per_view_relative_median": rel["per_view"].tolist(), "per_view_aligned": al.errors.tolist(),
        "azel_aligned": azel_errors(R_fit, R_ref @ al.Q),
    }
    if hyps is not None:  # the best hypothesis of each multiplex against the aligned reference: was it there?
        orc = np.array([geodesic_deg(H, R_ref[i] @ al.Q).min() for i, H in enumerate(hyps)])
        out["aligned_oracle"] = {"mean": float(orc.mean()), "median": float(np.median(orc))}
    return out


def analyse_ners_car(prep: Prepared, run: Path) -> dict:
    from fitter.inputs.collection import load_collection

    col = load_collection(prep.collection)
    ids = col.ids
    anns = read_ners_annotations(prep.extra["annotations"])
    P = prep.extra["P"]
    R_fit = _read_run_rotations(run, ids)
    R_opt = np.stack([col.cameras[i].R for i in ids])

    def ners(which: str) -> np.ndarray:
        out = []
        for i in ids:
            c = anns[i][which]
            if "T" in c and "fov" in c:
                h, w = col.load(i).mask.shape
                out.append(pixel_camera_from_pytorch3d(np.asarray(c["R"]), np.asarray(c["T"]), float(c["fov"]), h, w,
                                                       P).R)
            else:  # camera_ots has a rotation only: view along the optical axis
                out.append(rotation_from_pytorch3d(np.asarray(c["R"])) @ P.T)
        return np.stack(out)

    res = {"ids": ids, "ours_vs_optimized": compare_rotations(R_fit, R_opt, _multiplex_rotations(run, ids)),
           "initial_vs_optimized": compare_rotations(ners("camera_initial"), R_opt),
           "ots_vs_optimized": compare_rotations(ners("camera_ots"), R_opt),
           "azel_fit": _azel(R_fit).tolist(), "azel_ners": _azel(R_opt).tolist()}
    return res


def analyse_softras_car(prep: Prepared, run: Path) -> dict:
    from fitter.inputs.collection import load_collection

    col = load_collection(prep.collection)
    ids = col.ids
    views = json.loads((prep.collection / "softras_views.json").read_text())
    R_fit = _read_run_rotations(run, ids)
    R_gt = np.stack([col.cameras[i].R for i in ids])
    res = {"ids_n": len(ids), "ours_vs_gt": compare_rotations(R_fit, R_gt, _multiplex_rotations(run, ids))}
    el = np.array([views[i]["elevation"] for i in ids])
    per_view = np.asarray(res["ours_vs_gt"]["per_view_aligned"])
    res["aligned_by_elevation"] = {f"{e:+.0f}": {"mean": float(per_view[el == e].mean()),
                                                 "median": float(np.median(per_view[el == e])),
                                                 "frac_below_30": float((per_view[el == e] < 30).mean())}
                                   for e in np.unique(el)}
    return res


ANALYSE = {"ners_car": analyse_ners_car, "softras_car": analyse_softras_car}


# ----------------------------------------------------------------------------------------------------------------
# Running and printing
# ----------------------------------------------------------------------------------------------------------------
def _config(args, prep: Prepared) -> tuple[FitConfig, str]:
    """The FitConfig of one collection and where its base came from."""
    base = args.config or (prep.config_file if prep.config_file is not None and prep.config_file.is_file() else None)
    cfg = FitConfig.load(base) if base else FitConfig()
    if args.fast:
        for k, v in FAST.items():
            setattr(cfg, k, v)
    for k, v in prep.overrides.items():
        setattr(cfg, k, v)
    return cfg, str(base) if base else "FitConfig defaults"


def _git_state() -> str:
    """The commit the fitter ran at, with '+dirty' when fitter/ or deformable/ have uncommitted changes."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "fitter", "deformable"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + ("+dirty" if dirty else "") if head else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_one(name: str, data: Path, out_root: Path, args) -> dict:
    from fitter.results.evaluate import evaluate_run
    from fitter.run import fit_collection

    out = out_root / name
    rec: dict = {"name": name}
    t0 = time.time()
    try:
        prep = PREPARE[name](data, out, args)
    except Skip as e:
        print(f"[{name}] skipped: {e}", flush=True)
        return {**rec, "status": "skipped", "reason": str(e)}
    cfg, base = _config(args, prep)
    run = out / "run"
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "fit_config.json")
    cmd = (f"OMP_NUM_THREADS=1 python scripts/fit_collection.py {prep.collection} --out {run} "
           f"--template {prep.template} --config {out / 'fit_config.json'} --quiet")
    rec.update(collection=str(prep.collection), template=str(prep.template), run=str(run), command=cmd,
               notes=prep.notes, git=_git_state(), config_base=base,
               config={k: getattr(cfg, k) for k in ("grid", "elevation", "size", "rounds", "coarse_size", "prune_round",
                                                    "init_sizes")})
    print(f"[{name}] {'; '.join(prep.notes)}; config: {base}{' + --fast' if args.fast else ''}; "
          f"code {rec['git']}\n  $ {cmd}", flush=True)
    try:
        summary = fit_collection(prep.collection, run, cfg, template=prep.template, device=args.device,
                                 report=not args.no_report, progress=False)
    except Exception as e:  # noqa: BLE001 -- a fitter crash is a result to report, not a reason to stop the others
        tb = traceback.format_exc()
        print(f"[{name}] FIT FAILED: {type(e).__name__}: {e}\n{tb}", flush=True)
        return {**rec, "status": "failed", "error": f"{type(e).__name__}: {e}", "traceback": tb}
    rec["fit"] = {k: v for k, v in summary.items() if k != "metrics"}
    rec["metrics"] = summary.get("metrics") or evaluate_run(run, prep.collection, summary["split"], progress=False)
    hist = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    rec["last_round"] = hist[-1] if hist else None
    ids = sorted(json.loads((run / "cameras.json").read_text()))
    R_fit = _read_run_rotations(run, ids)
    rec["azel_fit"] = _azel(R_fit).tolist()
    gt_path = prep.collection / "cameras.json"
    if gt_path.is_file():  # every collection here with cameras.json has them in the template's frame
        gt = json.loads(gt_path.read_text())
        common = [k for k, i in enumerate(ids) if i in gt]
        if common:
            R_gt = np.stack([np.asarray(gt[ids[k]]["R"], dtype=np.float64) for k in common])
            rec["azel_errors"] = azel_errors(R_fit[common], R_gt)
    if name in ANALYSE:
        try:
            rec["viewpoints"] = ANALYSE[name](prep, run)
        except Exception as e:  # noqa: BLE001
            rec["analysis_error"] = f"{type(e).__name__}: {e}\n{traceback.format_exc()}"
    rec["seconds_total"] = round(time.time() - t0, 1)
    rec["status"] = "ok"
    return rec


def _fmt(v, spec=".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, (float, np.floating)):
        return format(float(v), spec)
    return str(v)


def print_table(rec: dict) -> None:
    name = rec["name"]
    print(f"\n### {name}: {rec['status']}")
    if rec["status"] != "ok":
        print(rec.get("reason") or rec.get("error"))
        if rec.get("command"):
            print(f"command: {rec['command']}")
        return
    m, f = rec["metrics"], rec["fit"]
    rows = [("instances fitted", f["instances"]), ("fit seconds", f["seconds"]),
            ("restarts (improved / final best)", f"{f['restarts']} ({f['restarts_improved']} / {f['restarts_final_best']})")]
    if m.get("masks"):
        rows += [("mask IoU soft / thresholded", f"{_fmt(m['masks']['soft'], '.3f')} / {_fmt(m['masks']['hard'], '.3f')}")]
    c = m.get("cameras")
    if c:
        rows += [("rotation error mean / median (deg)", f"{_fmt(c['rotation_mean'])} / {_fmt(c['rotation_median'])}"),
                 ("W1 az / az wrap / el (deg)", f"{_fmt(c['w_az'])} / {_fmt(c['w_az_wrap'])} / {_fmt(c['w_el'])}"),
                 ("entropy pred / gt (nats)", f"{_fmt(c['entropy_pred'], '.3f')} / {_fmt(c['entropy_gt'], '.3f')}")]
    s = m.get("shape")
    if s:
        rows += [("shape error fit / template", f"{_fmt(s['mean'], '.4f')} / {_fmt(s['template_mean'], '.4f')}")]
    ae = rec.get("azel_errors")
    if ae:
        rows += [("az / el error median, el bias, el gain", f"{_fmt(ae['az_median'])} / {_fmt(ae['el_median'])}, "
                  f"{_fmt(ae['el_bias'])}, {_fmt(ae['el_gain'])}")]
    lr = rec.get("last_round") or {}
    if "rot_err_oracle" in lr:
        rows += [("multiplex oracle rotation error (deg)", _fmt(lr["rot_err_oracle"]))]
    vp = rec.get("viewpoints")
    if vp:
        for key, label in (("ours_vs_optimized", "ours vs NeRS optimized"), ("initial_vs_optimized", "NeRS initial vs optimized"),
                           ("ots_vs_optimized", "NeRS ots vs optimized"), ("ours_vs_gt", "ours vs SoftRas GT")):
            if key not in vp:
                continue
            r = vp[key]
            rows += [(f"{label}: relative geodesic mean / median / p90",
                      f"{_fmt(r['relative_geodesic']['mean'])} / {_fmt(r['relative_geodesic']['median'])} / "
                      f"{_fmt(r['relative_geodesic']['p90'])} ({r['n_pairs']} pairs, "
                      f"{100 * r['relative_frac_below_30']:.0f}% < 30)"),
                     (f"{label}: |angle diff| mean / median", f"{_fmt(r['relative_angle_diff']['mean'])} / "
                      f"{_fmt(r['relative_angle_diff']['median'])}"),
                     (f"{label}: absolute (template frame) mean / median",
                      f"{_fmt(r['absolute']['mean'])} / {_fmt(r['absolute']['median'])}"),
                     (f"{label}: aligned mean / median",
                      f"{_fmt(r['aligned']['mean'])} / {_fmt(r['aligned']['median'])} "
                      f"({100 * r['aligned']['frac_below_30']:.0f}% < 30, alignment {r['alignment_angle_deg']:.1f} deg)")]
            if "aligned_oracle" in r:
                rows += [(f"{label}: aligned oracle (best hypothesis)",
                          f"{_fmt(r['aligned_oracle']['mean'])} / {_fmt(r['aligned_oracle']['median'])}")]
        if "aligned_by_elevation" in vp:
            rows += [("aligned error by GT elevation (median)", ", ".join(
                f"{e}: {_fmt(v['median'], '.0f')}" for e, v in vp["aligned_by_elevation"].items()))]
    w = max(len(k) for k, _ in rows)
    print(f"| {'metric'.ljust(w)} | value |\n|{'-' * (w + 2)}|-------|")
    for k, v in rows:
        print(f"| {k.ljust(w)} | {v} |")
    if name == "ners_car" and vp:
        print("\nper photo: fitted (az, el) | NeRS (az, el) | aligned err | median rel err")
        r = vp["ours_vs_optimized"]
        for k, i in enumerate(vp["ids"]):
            a, b = vp["azel_fit"][k], vp["azel_ners"][k]
            print(f"  {i[:18]:18s} ({a[0]:7.1f}, {a[1]:5.1f}) | ({b[0]:7.1f}, {b[1]:5.1f}) | "
                  f"{r['per_view_aligned'][k]:6.1f} | {r['per_view_relative_median'][k]:6.1f}")
    if name == "shoes10":
        print("\nfitted viewpoints (az, el): " + ", ".join(f"({a:.0f}, {e:.0f})" for a, e in rec["azel_fit"]))
    print(f"run: {rec['run']} (report.html there)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--which", default=",".join(COLLECTIONS), help="comma-separated subset of " + ",".join(COLLECTIONS))
    p.add_argument("--out", type=Path, default=Path("/tmp/cmfit_real"), help="output folder (outside the repository)")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the third-party data folder")
    p.add_argument("--config", default=None, help="base FitConfig JSON (per-collection grids override it)")
    p.add_argument("--fast", action="store_true", help="reduced development settings: " + json.dumps(FAST))
    p.add_argument("--device", default="cpu")
    p.add_argument("--softras-stride", type=int, default=1, help="use every N-th SoftRas view (120 in all)")
    p.add_argument("--softras-template", choices=("aeroplane", "car"), default="aeroplane")
    p.add_argument("--cub-n", type=int, default=60, help="instances of the synthetic CUB-viewpoint collection")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    a = p.parse_args(argv)
    which = [w.strip() for w in a.which.split(",") if w.strip()]
    bad = [w for w in which if w not in COLLECTIONS]
    if bad:
        p.error(f"unknown collections {bad}; choose from {', '.join(COLLECTIONS)}")
    out = a.out.resolve()
    if out == ROOT or ROOT in out.parents:
        p.error(f"--out {out} is inside the repository; third-party data must not be written there")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if "OMP_NUM_THREADS" not in os.environ:
        print("note: OMP_NUM_THREADS is not set; on a loaded machine set it to 1", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "real_collections.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for name in which:
        rec = run_one(name, a.data.resolve(), out, a)
        rec["fast"] = a.fast
        results[name] = rec
        print_table(rec)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(_round(results, 4), indent=1, default=str))
        tmp.replace(path)
    print(f"\nwrote {path}")
    return 0 if all(results[n]["status"] != "failed" for n in which) else 1


if __name__ == "__main__":
    sys.exit(main())
