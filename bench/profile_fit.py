#!/usr/bin/env python
"""Where a fit's time goes (not a test): cProfile of a fit, grouped by what the time is spent on.

    .venv/bin/python bench/profile_fit.py demo/collection --rounds 6 --out /tmp/prof

Runs ``fitter.run.fit_collection`` (defaults, or ``--config``) for ``--rounds`` rounds under cProfile and prints
the seconds and shares of: the rasteriser's forward and backward (compiled kernel or pure torch), the losses,
the nlopt restarts, the multiplex initialisation, preparing the collection, writing the RUN, and the rest
(Python and torch overhead of the optimiser). Appends a dated line to ``bench/results/profile.md`` unless
``--no-save``; the full cProfile table goes to ``--out``/profile.txt.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import provenance  # noqa: E402

# (label, predicate on (file, function name)); the first match takes a function's own time
GROUPS = [
    ("rasteriser forward", lambda f, n: ("rasterizer" in f and n == "forward") or n.startswith("soft_raster_forward")),
    ("rasteriser backward", lambda f, n: ("rasterizer" in f and n == "backward") or n.startswith("soft_raster_backward")),
    ("rasteriser (other)", lambda f, n: "deformable/rasterizer" in f),
    ("losses", lambda f, n: "fitter/losses.py" in f),
    ("nlopt restarts", lambda f, n: "fitter/restarts.py" in f or "nlopt" in f),
    ("preparing the collection", lambda f, n: "fitter/inputs/preprocess.py" in f or "fitter/inputs/collection.py" in f
     or "cv2" in f),
    ("writing the RUN", lambda f, n: "fitter/results/outputs.py" in f or "deformable/io.py" in f or "atomic.py" in f),
]


def grouped_seconds(stats: pstats.Stats) -> dict[str, float]:
    """Own time (tottime) of every profiled function, summed by :data:`GROUPS` (the rest: ``other``)."""
    out = {label: 0.0 for label, _ in GROUPS}
    out["other (optimiser, torch ops, Python)"] = 0.0
    for (file, _line, name), (_cc, _nc, tottime, _ct, _callers) in stats.stats.items():
        for label, pred in GROUPS:
            if pred(file, name):
                out[label] += tottime
                break
        else:
            out["other (optimiser, torch ops, Python)"] += tottime
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("collection")
    p.add_argument("--rounds", type=int, default=6, help="rounds of the schedule to run (the default fit has 32)")
    p.add_argument("--config", default=None, help="JSON of FitConfig fields")
    p.add_argument("--out", default="/tmp/cmfit_profile")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-save", action="store_true")
    a = p.parse_args(argv)

    import torch

    if a.threads:
        torch.set_num_threads(a.threads)
    from deformable.rasterizer import backend
    from fitter.config import FitConfig
    from fitter.run import fit_collection

    cfg = FitConfig.from_json(json.loads(Path(a.config).read_text())) if a.config else FitConfig()
    cfg.rounds = a.rounds
    out = Path(a.out)
    prof = cProfile.Profile()
    t0 = time.time()
    prof.enable()
    fit_collection(a.collection, out / "run", cfg, progress=False, report=False, evaluate=False)
    prof.disable()
    wall = time.time() - t0
    stats = pstats.Stats(prof)
    groups = grouped_seconds(stats)
    total = sum(groups.values())
    lines = [f"{k:40s} {v:8.1f} s  {100 * v / total:5.1f}%" for k, v in groups.items()]
    print(f"wall {wall:.1f} s (profiled {total:.1f} s), rasteriser: {backend()}")
    print("\n".join(lines))
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(40)
    (out / "profile.txt").write_text(buf.getvalue())
    if not a.no_save:
        shares = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in groups.items())
        provenance.append("profile.md", "bench/profile_fit.py results (own time per group, cProfile)",
                          f"- {time.strftime('%Y-%m-%d')}, commit {provenance.commit()}, `bench/profile_fit.py "
                          f"{a.collection} --rounds {a.rounds}{' --config ' + a.config if a.config else ''}`, "
                          f"{provenance.machine()}, {torch.get_num_threads()} threads, {provenance.load()}, "
                          f"{backend()}: wall {wall:.0f} s; {shares}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
