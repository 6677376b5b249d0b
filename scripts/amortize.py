#!/usr/bin/env python
"""Train the amortised f (shape, texture) and g (camera) on a fit RUN: ``amortize.py RUN [--epochs N]``.

Writes RUN/amortized/ (weights.pt, config.json, log.jsonl, checkpoint.pt); see learn/train.py. Under
``torchrun --nproc_per_node=P`` it trains with DistributedDataParallel (rank 0 writes; gloo on CPU, nccl on GPUs).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter import cli  # noqa: E402
from fitter.distributed import init_from_env  # noqa: E402
from learn.train import TrainConfig, train_amortized  # noqa: E402


@cli.entry
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = TrainConfig()
    p.add_argument("run", help="a finished fit RUN folder (scripts/fit_collection.py)")
    p.add_argument("--collection", default=None, help="the collection the RUN was fitted on (default: recorded in RUN)")
    p.add_argument("--out", default=None, help="output folder (default RUN/amortized)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--size", type=int, default=d.size, help="crop side fed to the encoder (px)")
    p.add_argument("--width", type=int, default=d.width, help="ResNet-18 first-stage width (64 = standard)")
    p.add_argument("--render-size", type=int, default=d.render_size, help="render-loss resolution (0: no render loss)")
    p.add_argument("--render-samples", type=int, default=d.render_samples, help="samples per batch rendered (0: all)")
    p.add_argument("--rotation", choices=("6d", "quat"), default=d.rotation, help="g's rotation parametrisation")
    p.add_argument("--uv-residual", action="store_true", help="also predict a residual UV image")
    p.add_argument("--weights", default=None, help="local ResNet-18 weights file (torchvision key names)")
    p.add_argument("--novel-views", type=int, default=d.novel_views,
                   help="views of each fitted instance rendered from new viewpoints as extra samples (0: photos only)")
    p.add_argument("--val-split", default=None, help="log g's rotation error on this split each epoch (not trained on)")
    p.add_argument("--config", default=None, help="JSON file of TrainConfig fields (options above override it)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default="cpu")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(p)
    a = p.parse_args(argv)
    dist = init_from_env(a.device)
    cli.setup_logging(a.debug, quiet=dist is not None and not dist.is_main)
    cfg = cli.config_from_file(a.config, TrainConfig.from_json) if a.config else TrainConfig()
    for name in ("epochs", "batch_size", "lr", "size", "width", "render_size", "render_samples", "weights", "seed", "rotation",
                 "novel_views"):
        v = getattr(a, name)
        if v is not None and (a.config is None or v != getattr(d, name)):
            setattr(cfg, name, v)
    if a.uv_residual:
        cfg.uv_residual = True
    try:
        summary = train_amortized(a.run, a.collection, a.out, cfg, device=a.device if dist is None else str(dist.device),
                                  resume=a.resume, progress=not a.quiet, val_split=a.val_split, dist=dist)
    finally:
        if dist is not None:
            import torch.distributed
            torch.distributed.destroy_process_group()
    if dist is None or dist.is_main:
        print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
