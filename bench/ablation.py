#!/usr/bin/env python
"""The paper's ablations on the built-in synthetic collection: full multiplex, CMR-nokp (--cameras 1), noTex,
no nlopt restarts, free per-instance textures. Prints a markdown table and writes OUT/ablation.json.

    python bench/ablation.py [--collection demo/collection] [--out bench_out/ablation] [--variants full,nokp,...]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.config import FitConfig  # noqa: E402
from fitter.run import fit_collection  # noqa: E402
from fitter.synthetic import SyntheticConfig, make_collection  # noqa: E402

VARIANTS = {
    "full": {},
    "nokp (--cameras 1)": {"grid": (1, 1), "prune_to": 1, "restarts": False},
    "noTex (--no-texture)": {"texture": False},
    "no restarts": {"restarts": False},
    "free texture": {"free_texture": True},
}
KEYS = {"full": "full", "nokp": "nokp (--cameras 1)", "notex": "noTex (--no-texture)", "norestarts": "no restarts",
        "free": "free texture"}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--collection", default="demo/collection")
    p.add_argument("--out", default="bench_out/ablation")
    p.add_argument("--variants", default="full,nokp,notex,norestarts,free")
    p.add_argument("--config", default=None, help="base FitConfig JSON")
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    col = Path(a.collection)
    if not (col / "cameras.json").exists():
        print(f"generating the synthetic collection in {col}")
        make_collection(col, SyntheticConfig(n=120, n_test=20, seed=0))
    rows = {}
    for key in a.variants.split(","):
        name = KEYS[key]
        cfg = FitConfig.load(a.config) if a.config else FitConfig()
        for k, v in VARIANTS[name].items():
            setattr(cfg, k, v)
        t0 = time.time()
        s = fit_collection(col, Path(a.out) / key, cfg, device=a.device, report=False, progress=False)
        m = s.get("metrics", {})
        cam, masks, shape = m.get("cameras") or {}, m.get("masks") or {}, m.get("shape") or {}
        rows[name] = {"seconds": round(time.time() - t0, 1), "rot_err_mean": cam.get("rotation_mean"),
                      "rot_err_median": cam.get("rotation_median"), "w_az": cam.get("w_az"),
                      "w_az_wrap": cam.get("w_az_wrap"), "w_el": cam.get("w_el"), "entropy": cam.get("entropy_pred"),
                      "entropy_gt": cam.get("entropy_gt"), "iou_soft": masks.get("soft"),
                      "shape_error": shape.get("mean"), "shape_error_template": shape.get("template_mean"),
                      "restarts": s.get("restarts"), "restarts_final_best": s.get("restarts_final_best")}
        print(name, json.dumps(rows[name]), flush=True)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "ablation.json").write_text(json.dumps(rows, indent=2))
    cols = ["rot_err_mean", "rot_err_median", "w_az", "w_az_wrap", "w_el", "entropy", "iou_soft", "shape_error",
            "shape_error_template", "restarts", "seconds"]
    print("\n| variant | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
