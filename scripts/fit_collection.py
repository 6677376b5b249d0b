#!/usr/bin/env python
"""Fit shape, texture and camera-multiplexes to a whole collection: ``fit_collection.py COLLECTION [--out RUN]``.

Under ``torchrun --nproc_per_node=P`` (and ``--nnodes``/``--rdzv-endpoint`` across machines) the instances are
sharded over the P processes (gloo on CPU, nccl with ``--device cuda``); see README "Scaling out".
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.frame import AXES  # noqa: E402
from fitter import cli  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.distributed import init_from_env  # noqa: E402
from fitter.run import fit_collection  # noqa: E402


def parse_grid(text: str) -> tuple[int, int]:
    try:
        a, e = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--grid expects AZxEL such as 8x5, got {text!r}")
    return a, e


@cli.entry
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("collection", help="folder layout (images/, masks/, template.obj, ...) or a CUB root with cachedir/")
    p.add_argument("--out", default=None, help="RUN folder (default: COLLECTION/../<name>_run)")
    p.add_argument("--template", default=None, help="template mesh (default: COLLECTION/template.*)")
    p.add_argument("--config", default=None, help="JSON file of FitConfig fields (e.g. configs/quality.json); "
                   "command-line options below override it")
    p.add_argument("--up", choices=AXES, default=None,
                   help="the template file's up axis (default z, or the --config file's)")
    p.add_argument("--forward", choices=AXES, default=None,
                   help="the template file's forward axis: towards the head / front (default -y)")
    p.add_argument("--cameras", type=int, default=None, help="hypotheses per instance; 1 = no multiplex (CMR-nokp). "
                   "Default 40 = the 8x5 grid")
    p.add_argument("--grid", type=parse_grid, default=None, help="multiplex grid AZxEL (8x1 with --elevation 20 for cars)")
    p.add_argument("--elevation", type=float, default=None, help="fixed grid elevation in degrees")
    p.add_argument("--prune", type=int, default=None, help="hypotheses kept after pruning (default 4; at least 1)")
    p.add_argument("--size", type=int, default=None, help="final fitting resolution in pixels (default 128)")
    p.add_argument("--rounds", type=int, default=None, help="alternation rounds")
    p.add_argument("--batch-order", choices=("random", "stratified"), default=None,
                   help="mini-batches from a uniform permutation (default) or one instance of each stratum of the "
                        "collection per batch: even shares for the processes of a distributed run")
    p.add_argument("--split", default=None, help="train|test|all (default: train if splits.json exists, else all)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    p.add_argument("--no-texture", action="store_true", help="mask loss only (U-CMR noTex)")
    p.add_argument("--free-texture", action="store_true", help="per-instance UV images without the shared basis")
    p.add_argument("--no-restarts", action="store_true", help="disable nlopt restarts")
    p.add_argument("--no-instances", action="store_true", help="skip writing instances/<id>.obj")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--keep-implausible", action="store_true",
                   help="fit instances whose mask looks wrong (inverted, all-object, a photo, a few pixels) instead "
                        "of skipping them; they are still warned about")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(p)
    a = p.parse_args(argv)

    dist = init_from_env(a.device)
    cli.setup_logging(a.debug, quiet=dist is not None and not dist.is_main)  # rank 0 speaks for the run
    for name in ("rounds", "size", "prune"):
        v = getattr(a, name)
        if v is not None and v < 1:  # 0 would silently mean "no pruning" / "no rounds"
            p.error(f"--{name} must be at least 1, got {v}")
    cfg = cli.config_from_file(a.config, FitConfig.from_json) if a.config else FitConfig()
    if a.grid is not None:
        cfg.grid = a.grid
    if a.cameras is not None:
        if a.cameras == 1:
            cfg.grid, cfg.prune_to, cfg.restarts = (1, 1), 1, False
        elif a.cameras != cfg.n_cameras:
            p.error(f"--cameras {a.cameras} does not match the grid {cfg.grid[0]}x{cfg.grid[1]}; use --grid")
    for name in ("elevation", "size", "rounds", "seed", "up", "forward"):
        if getattr(a, name) is not None:
            setattr(cfg, name, getattr(a, name))
    if a.batch_order is not None:
        cfg.batch_order = a.batch_order
    if a.prune is not None:
        cfg.prune_to = a.prune
    try:
        cfg.template_frame
    except ValueError as e:
        p.error(f"--up {cfg.up} --forward {cfg.forward}: {e}")
    if a.no_texture:
        cfg.texture = False
    if a.free_texture:
        cfg.free_texture = True
    if a.no_restarts:
        cfg.restarts = False
    out = Path(a.out) if a.out else Path(a.collection).resolve().parent / (Path(a.collection).resolve().name + "_run")
    try:
        summary = fit_collection(a.collection, out, cfg, template=a.template, split=a.split,
                                 device=a.device if dist is None else str(dist.device), resume=a.resume,
                                 write_instances=not a.no_instances, report=not a.no_report, progress=not a.quiet,
                                 keep_implausible=a.keep_implausible, dist=dist)
    finally:
        if dist is not None:
            import torch.distributed
            torch.distributed.destroy_process_group()
    if dist is None or dist.is_main:
        print(json.dumps(summary, indent=2))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
