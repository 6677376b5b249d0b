"""The category suite (not a test): one synthetic collection per real template, fitted with the defaults.

Each category differs only in its template file and the file's declared frame (``fitter.synthetic.category_suite``). Prints
and writes a table: rotation error mean / median, the fraction beyond 45 degrees, the oracle (the best of the
kept hypotheses), azimuth / elevation Wasserstein, soft mask IoU, shape error (and the undeformed template's),
stretch (the median over the instances of each fitted mesh's largest edge stretch: spikes), seconds; and for
every instance off by more than 45 degrees the reason (``failure classes``):

* ``never found``: no hypothesis of the initial 40 was within 30 degrees of the truth;
* ``lost``: one was, but none of the kept hypotheses is at the end;
* ``beaten``: a kept hypothesis is within 30 degrees, yet another one has the higher softmin weight;
* ``twin`` (across the three): the chosen camera is within 30 degrees of the true camera's depth-reversed twin
  (``D R M``, the same silhouette for a mirror-symmetric shape; docs/conventions.md#reflection);
* ``front_back`` (across the three): within 30 degrees of the truth turned 180 degrees about the template's up
  axis (``R Rz(180)`` in cmfit's frame: the object seen facing the other way; near a front or back view it
  has almost the same silhouette).

    .venv/bin/python bench/categories.py --quick            # 32 images of 112 px per category
    .venv/bin/python bench/categories.py                    # 100 images of 160 px (the full suite)
    .venv/bin/python bench/categories.py --only cow,car --jobs 2
    .venv/bin/python bench/categories.py --seeds 0,1              # two fits per category: the chance spread
    .venv/bin/python bench/categories.py --only horse_tilted,car_tilted   # under CUB's SfM cameras: leaning
    .venv/bin/python bench/categories.py --only car_close --focal-from-data --work DIR   # close up, in perspective

Collections and RUNs go under ``--work`` (default ``/tmp/cmfit_categories``); a finished RUN is reused unless
``--refit``. Results: ``bench/results/categories-<date>-<mode>.json`` (``-<date>-<HHMM>-<mode>`` when the day's
file exists) and a dated block in
``bench/results/categories.md``.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as dt
import json
import multiprocessing as mp
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import provenance  # noqa: E402

from fitter.synthetic.category_suite import (FULL, QUICK, SUITE, find_data_dir, make_category_collection,  # noqa: E402
                                             suite_category)

RESULTS = ROOT / "bench" / "results"


def _rotation_errors(pred: dict, gt: dict, ids: list[str]) -> np.ndarray:
    from fitter.results.metrics import rotation_errors

    return rotation_errors(np.stack([pred[i].R for i in ids]), np.stack([gt[i].R for i in ids]))


def failure_classes(log_rows: list[dict], final_err: np.ndarray, final_oracle: np.ndarray,
                    twin_err: np.ndarray | None = None, far: float = 45.0, near: float = 30.0,
                    front_back_err: np.ndarray | None = None) -> dict:
    """Counts of the instances off by more than ``far`` degrees, by cause (module docstring), and of those whose
    camera is within ``near`` of the truth's depth-reversed twin (``twin_err``: each instance's error to it) or
    of the truth facing the other way (``front_back_err``)."""
    grid = next((e.get("rot_err_oracle_grid_each") for e in log_rows if e.get("round") == -1), None)
    out = {"never_found": 0, "lost": 0, "beaten": 0, "unknown": 0}
    if twin_err is not None:
        out["twin"] = int(((final_err > far) & (twin_err <= near)).sum())
    if front_back_err is not None:
        out["front_back"] = int(((final_err > far) & (front_back_err <= near)).sum())
    for n in np.nonzero(final_err > far)[0]:
        if final_oracle[n] <= near:
            out["beaten"] += 1
        elif grid is None:
            out["unknown"] += 1
        elif grid[n] > near:
            out["never_found"] += 1
        else:
            out["lost"] += 1
    return out


def fit_one(name: str, mode: str, work: str, refit: bool, threads: int, overrides: dict | None = None,
            seed: int = 0, rescore: bool = False, focal_from_data: bool = False) -> dict:
    """Build (or reuse) the collection of one category, fit it with the defaults (and ``seed``) and score it
    (a reused RUN with its summary's metrics, or with ``rescore`` with today's :func:`evaluate_run`); with
    ``focal_from_data`` a close-range row is fitted with its photos' focal length (``meta.json``'s ``focal_px``)."""
    import torch

    torch.set_num_threads(threads)
    from deformable.cameras import PixelCamera
    from fitter.inputs.collection import read_cameras_json
    from fitter.config import FitConfig
    from fitter.run import fit_collection

    cat = suite_category(name)
    settings = QUICK if mode == "quick" else FULL
    col = Path(work) / mode / name
    run = Path(work) / mode / (f"{name}_run" if seed == 0 else f"{name}_run_seed{seed}")
    if not (col / "meta.json").is_file():
        make_category_collection(cat, col, settings)
    focal = json.loads((col / "meta.json").read_text()).get("focal_px")
    if focal_from_data and focal is not None:
        overrides = {**(overrides or {}), "focal": focal}
    t0 = time.time()
    fitted = refit or not (run / "summary.json").is_file()
    if fitted:
        cfg = FitConfig.from_json({**(overrides or {}), "seed": seed, "up": cat.up, "forward": cat.forward})
        fit_collection(col, run, cfg, progress=False, report=False)
    summary = json.loads((run / "summary.json").read_text())
    m = summary.get("metrics") or {}
    if rescore and not fitted:
        from fitter.results.evaluate import evaluate_run

        m = evaluate_run(run, col, progress=False)
    pred = read_cameras_json(run / "cameras.json")
    gt = read_cameras_json(col / "cameras.json")
    ids = sorted(set(pred) & set(gt))
    err = _rotation_errors(pred, gt, ids)
    # each true camera's depth-reversed twin, taken in cmfit's frame (where the mirror is x), back in the file's
    frame = cat.frame
    twins, turned = {}, {}
    half_turn = np.diag([-1.0, -1.0, 1.0])                     # 180 degrees about cmfit's up axis (z)
    for i in ids:
        R = frame.rotation_from_file(gt[i].R)
        twin = PixelCamera(R, gt[i].s, gt[i].t).depth_reversed()
        twins[i] = PixelCamera(frame.rotation_to_file(twin.R), twin.s, twin.t)
        turned[i] = PixelCamera(frame.rotation_to_file(R @ half_turn), gt[i].s, gt[i].t)
    twin_err = _rotation_errors(pred, twins, ids)
    front_back_err = _rotation_errors(pred, turned, ids)
    mp_json = json.loads((run / "multiplex.json").read_text())
    oracle = np.array([min(float(_rotation_errors({0: PixelCamera.from_json(h)}, {0: gt[i]}, [0])[0])
                           for h in mp_json[i]) for i in ids])
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    cams, masks, shape = m.get("cameras") or {}, m.get("masks") or {}, m.get("shape") or {}
    stretch = max_edge_stretch(run, ids)
    return {
        "category": name, "seed": seed, "template": cat.template, "frame": {"up": cat.up, "forward": cat.forward},
        "n": len(ids), "rotation_mean": float(err.mean()), "rotation_median": float(np.median(err)),
        "beyond_45": float((err > 45).mean()), "oracle_mean": float(oracle.mean()),
        "w_az": cams.get("w_az"), "w_el": cams.get("w_el"), "iou": masks.get("soft"),
        "shape": shape.get("mean"), "shape_template": shape.get("template_mean"),
        "stretch": None if not stretch else float(np.median(stretch)),
        "seconds": summary.get("seconds"), "fit_seconds_this_call": round(time.time() - t0, 1),
        "failures": failure_classes(rows, err, oracle, twin_err, front_back_err=front_back_err),
        "errors": {i: round(float(e), 2) for i, e in zip(ids, err)},
    }


def max_edge_stretch(run: Path, ids: list[str]) -> list[float]:
    """Each fitted mesh's largest edge stretch (:func:`fitter.results.outputs.read_run_edge_stretch`): the
    generator's own instances measure 1.1 (aeroplane) to 3.0 (bear) at the median. Empty where the RUN wrote no
    meshes."""
    from fitter.results.outputs import read_run_edge_stretch

    return [float(r.max()) for r in read_run_edge_stretch(run, ids).values()]


def format_table(results: list[dict]) -> str:
    def f(x, spec=".1f"):
        return "n/a" if x is None else format(x, spec)

    head = ("| category | mean | median | > 45 | oracle | W az | W el | IoU | shape (template) | stretch | s | "
            "never found / lost / beaten |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in results:
        fc = r["failures"]
        name = r["category"] if not r.get("seed") else f"{r['category']} (seed {r['seed']})"
        lines.append(f"| {name} | {f(r['rotation_mean'])} | {f(r['rotation_median'])} | "
                     f"{100 * r['beyond_45']:.0f}% | {f(r['oracle_mean'])} | {f(r['w_az'])} | {f(r['w_el'])} | "
                     f"{f(r['iou'], '.3f')} | {f(r['shape'], '.4f')} ({f(r['shape_template'], '.4f')}) | "
                     f"{f(r.get('stretch'), '.2f')} | {f(r['seconds'], '.0f')} | "
                     f"{fc['never_found']} / {fc['lost']} / {fc['beaten']} |")
    return head + "\n".join(lines) + "\n"


def seed_summary(results: list[dict]) -> str:
    """Per category over its seeds: the mean of the rotation means, medians and fractions beyond 45 degrees, and
    the range of the means (how far one fit's mean lies from another's by chance). Empty with one seed each."""
    by: dict[str, list[dict]] = {}
    for r in results:
        by.setdefault(r["category"], []).append(r)
    if all(len(rs) < 2 for rs in by.values()):
        return ""
    lines = ["| category | seeds | mean (range) | median | > 45 |", "|---|---|---|---|---|"]
    for name, rs in by.items():
        m = [r["rotation_mean"] for r in rs]
        lines.append(f"| {name} | {len(rs)} | {np.mean(m):.1f} ({min(m):.1f} to {max(m):.1f}) | "
                     f"{np.mean([r['rotation_median'] for r in rs]):.1f} | "
                     f"{100 * np.mean([r['beyond_45'] for r in rs]):.0f}% |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="32 images of 112 px per category instead of 100 of 160")
    p.add_argument("--only", default=None, help="comma-separated categories (default: all nine); <category>_tilted "
                   "is one under CUB's SfM cameras, leaning in its images")
    p.add_argument("--jobs", type=int, default=2, help="categories fitted at once, one thread each")
    p.add_argument("--threads", type=int, default=None, help="torch threads per fit (default: cores / jobs)")
    p.add_argument("--work", default="/tmp/cmfit_categories", help="collections and RUNs")
    p.add_argument("--refit", action="store_true", help="fit again even where a finished RUN exists")
    p.add_argument("--rescore", action="store_true",
                   help="score reused RUNs with the current metrics, not the ones their fit recorded")
    p.add_argument("--config", default=None, help="JSON of FitConfig fields for an experiment (the suite's "
                   "measurements use the defaults: leave this out)")
    p.add_argument("--seeds", default=None, help="comma-separated fit seeds (FitConfig.seed); several measure how "
                   "much a category's numbers move by chance (RUN folders <category>_run_seed<k> for k > 0; default: "
                   "the --config's seed, else 0)")
    p.add_argument("--focal-from-data", action="store_true", help="fit a close-range row (<category>_close) with "
                   "its photos' focal length (--focal), as a user who knows the camera would; give it its own --work")
    p.add_argument("--no-save", action="store_true", help="print only; write nothing to bench/results")
    a = p.parse_args(argv)
    if find_data_dir() is None:
        print("skipped: ../shared/data (the templates) is not here", file=sys.stderr)
        return 0
    names = [c.name for c in SUITE] if a.only is None else [n.strip() for n in a.only.split(",") if n.strip()]
    for n in names:
        try:
            suite_category(n)
        except (KeyError, FileNotFoundError) as e:
            p.error(str(e).strip('"'))
    mode = "quick" if a.quick else "full"
    t0 = time.time()
    threads = a.threads or max(1, mp.cpu_count() // max(1, a.jobs))
    with cf.ProcessPoolExecutor(max_workers=max(1, a.jobs), mp_context=mp.get_context("spawn")) as ex:
        overrides = json.loads(Path(a.config).read_text()) if a.config else None
        if a.seeds is not None and "seed" in (overrides or {}):
            p.error("give the fit seeds with --seeds or in --config, not both")
        seeds = ([int(x) for x in a.seeds.split(",") if x.strip()] if a.seeds is not None
                 else [int((overrides or {}).get("seed", 0))])
        futs = {(n, k): ex.submit(fit_one, n, mode, a.work, a.refit, threads, overrides, k, a.rescore,
                                  a.focal_from_data)
                for k in seeds for n in names}
        results = []
        for n, k in futs:
            r = futs[(n, k)].result()
            print(f"{n}{f' (seed {k})' if k else ''}: {r['rotation_mean']:.1f} / {r['rotation_median']:.1f} degrees, oracle "
                  f"{r['oracle_mean']:.1f}, {100 * r['beyond_45']:.0f}% beyond 45, failures {r['failures']}",
                  flush=True)
            results.append(r)
    table = format_table(results)
    summary = seed_summary(results)
    if summary:
        table += "\nOver the seeds:\n\n" + summary
    print(table)
    if not a.no_save:
        RESULTS.mkdir(parents=True, exist_ok=True)
        day = dt.date.today().isoformat()
        cmd = "bench/categories.py " + " ".join(argv if argv is not None else sys.argv[1:])
        meta = {"date": day, "commit": provenance.commit(), "command": cmd, "mode": mode,
                "machine": f"{platform.machine()}, {mp.cpu_count()} cores, no GPU", "jobs": a.jobs,
                "wall_seconds": round(time.time() - t0, 1), "results": results}
        out = RESULTS / f"categories-{day}-{mode}.json"
        if out.exists():  # a second run of the day keeps the first's
            out = RESULTS / f"categories-{day}-{dt.datetime.now():%H%M}-{mode}.json"
        out.write_text(json.dumps(meta, indent=1))
        with open(RESULTS / "categories.md", "a") as f:
            f.write(f"\n## {day}, commit {meta['commit']}, `{cmd}`, {meta['machine']}, {a.jobs} jobs, "
                    f"{meta['wall_seconds']:.0f} s wall\n\n{table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
