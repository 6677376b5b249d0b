"""The amortisation's command lines: ``cmfit-amortize``, ``cmfit-predict`` and ``cmfit-compare``.

``scripts/amortize.py``, ``scripts/predict.py`` and ``scripts/compare.py`` call these ``main`` functions (the
README's commands); ``pyproject.toml`` installs them as console scripts. As in :mod:`fitter.commands`, a
``--config`` file replaces the defaults and the options typed replace it (:func:`fitter.cli.given`), and the
mapping from arguments to settings is a function of its own (tests/test_cli.py).
"""
from __future__ import annotations

import argparse
import json

from fitter import cli
from learn.compare import METHODS, CompareConfig
from learn.train import TrainConfig

__all__ = [
    "amortize_config",
    "amortize_main",
    "amortize_parser",
    "compare_config",
    "compare_main",
    "compare_parser",
    "predict_main",
    "predict_parser",
]

SUPPRESS = argparse.SUPPRESS


# ----------------------------------------------------------------------------------------------------------------
# cmfit-amortize (scripts/amortize.py)
# ----------------------------------------------------------------------------------------------------------------
AMORTIZE_DOC = """Train the amortised f (shape, texture) and g (camera) on a fit RUN: ``amortize.py RUN [--epochs N]``.

Writes RUN/amortized/ (weights.pt, config.json, log.jsonl, checkpoint.pt); see learn/train.py. Under
``torchrun --nproc_per_node=P`` it trains with DistributedDataParallel (rank 0 writes; gloo on CPU, nccl on GPUs).
"""

# command-line destinations that are TrainConfig fields of the same name
_TRAIN_FIELDS = ("epochs", "batch_size", "lr", "size", "width", "render_size", "render_samples", "rotation",
                 "uv_residual", "weights", "novel_views", "seed")


def amortize_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/amortize.py``; options that are TrainConfig fields are absent from the parsed
    arguments unless typed (their defaults are TrainConfig's or the ``--config`` file's)."""
    d = TrainConfig()
    p = argparse.ArgumentParser(description=AMORTIZE_DOC, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run", help="a finished fit RUN folder (scripts/fit_collection.py)")
    p.add_argument("--collection", default=None, help="the collection the RUN was fitted on (default: recorded in RUN)")
    p.add_argument("--out", default=None, help="output folder (default RUN/amortized)")
    p.add_argument("--config", default=None, help="JSON file of TrainConfig fields (options below override it)")
    p.add_argument("--epochs", type=int, default=SUPPRESS, help=f"default {d.epochs}")
    p.add_argument("--batch-size", type=int, default=SUPPRESS, help=f"default {d.batch_size}")
    p.add_argument("--lr", type=float, default=SUPPRESS, help=f"default {d.lr}")
    p.add_argument("--size", type=int, default=SUPPRESS, help=f"crop side fed to the encoder (px; default {d.size})")
    p.add_argument("--width", type=int, default=SUPPRESS,
                   help=f"ResNet-18 first-stage width (64 = standard; default {d.width})")
    p.add_argument("--render-size", type=int, default=SUPPRESS,
                   help=f"render-loss resolution (0: no render loss; default {d.render_size})")
    p.add_argument("--render-samples", type=int, default=SUPPRESS,
                   help=f"samples per batch rendered (0: all; default {d.render_samples})")
    p.add_argument("--rotation", choices=("6d", "quat"), default=SUPPRESS,
                   help=f"g's rotation parametrisation (default {d.rotation})")
    p.add_argument("--uv-residual", action=argparse.BooleanOptionalAction, default=SUPPRESS,
                   help=f"also predict a residual UV image (default {d.uv_residual})")
    p.add_argument("--weights", default=SUPPRESS, help="local ResNet-18 weights file (torchvision key names)")
    p.add_argument("--novel-views", type=int, default=SUPPRESS,
                   help="views of each fitted instance rendered from new viewpoints as extra samples (0: photos only; "
                        f"default {d.novel_views})")
    p.add_argument("--val-split", default=None, help="log g's rotation error on this split each epoch (not trained on)")
    p.add_argument("--seed", type=int, default=SUPPRESS, help=f"default {d.seed}")
    p.add_argument("--device", default="cpu")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                   help="write weights.pt and checkpoint.pt after an epoch once this long has passed since the last "
                        "write, and after the last epoch (0: every epoch)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(p)
    return p


def amortize_config(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig an ``amortize.py`` command line asks for: TrainConfig's defaults, replaced by the
    ``--config`` file's values, replaced by the options typed (``--epochs 960`` overrides a file's 240).

    Args:
        args: ``amortize_parser().parse_args(argv)``.

    Returns:
        the settings of the training.
    """
    cfg = cli.config_from_file(args.config, TrainConfig.from_json) if args.config else TrainConfig()
    for name, value in cli.given(args, _TRAIN_FIELDS).items():
        setattr(cfg, name, value)
    return cfg


@cli.entry
def amortize_main(argv: list[str] | None = None) -> int:
    """``cmfit-amortize`` / ``scripts/amortize.py``."""
    from learn.train import train_amortized

    from fitter.distributed import process_group

    a = amortize_parser().parse_args(argv)
    cfg = amortize_config(a)
    with process_group(a.device) as dist:    # DistributedDataParallel when launched by torchrun, else None
        cli.setup_logging(a.debug, quiet=dist is not None and not dist.is_main)
        summary = train_amortized(a.run, a.collection, a.out, cfg, device=a.device if dist is None else str(dist.device),
                                  resume=a.resume, progress=not a.quiet, val_split=a.val_split, dist=dist,
                                  checkpoint_seconds=a.checkpoint_every)
    if dist is None or dist.is_main:
        print(json.dumps(summary, indent=2))
    return 0


# ----------------------------------------------------------------------------------------------------------------
# cmfit-predict (scripts/predict.py)
# ----------------------------------------------------------------------------------------------------------------
PREDICT_DOC = """Predict shape, texture and camera from one photo with the amortised f and g:
``predict.py IMAGE [--mask MASK] --run RUN [--out DIR] [--refine STEPS]``.

Writes a textured mesh.obj, camera.json and renders from the predicted and two novel views (learn/inference.py).
Without --mask the predicted silhouette is reported as the object (silhouette.png).
"""


def predict_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/predict.py``."""
    p = argparse.ArgumentParser(description=PREDICT_DOC, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("image")
    p.add_argument("--mask", default=None, help="object mask (white object); optional")
    p.add_argument("--box", type=float, nargs=4, default=None, metavar=("X1", "Y1", "X2", "Y2"),
                   help="object box in pixels when there is no mask (default: the whole image)")
    p.add_argument("--run", required=True, help="fit RUN with amortized/weights.pt")
    p.add_argument("--out", default=None, help="output folder (default IMAGE_STEM_pred beside the image)")
    p.add_argument("--refine", type=int, default=0, metavar="STEPS", help="test-time optimisation steps after the "
                   "prediction (learned model frozen)")
    p.add_argument("--weights", default=None, help="amortised weights (default RUN/amortized/weights.pt)")
    p.add_argument("--device", default="cpu")
    cli.add_common(p)
    return p


@cli.entry
def predict_main(argv: list[str] | None = None) -> int:
    """``cmfit-predict`` / ``scripts/predict.py``."""
    from learn.inference import predict_file

    a = predict_parser().parse_args(argv)
    summary = predict_file(a.image, a.run, a.mask, a.out, a.refine, a.weights, a.device, box=a.box)
    print(json.dumps(summary, indent=1))
    return 0


# ----------------------------------------------------------------------------------------------------------------
# cmfit-compare (scripts/compare.py)
# ----------------------------------------------------------------------------------------------------------------
COMPARE_DOC = """Amortised vs test-time optimisation vs amortised + refinement on held-out images:
``compare.py COLLECTION --run RUN [--split test] [--out DIR]``. See learn/compare.py for what is written.
"""


def compare_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/compare.py`` (no option file: every default is CompareConfig's)."""
    d = CompareConfig()
    p = argparse.ArgumentParser(description=COMPARE_DOC, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("collection")
    p.add_argument("--run", required=True, help="fit RUN with amortized/weights.pt (scripts/amortize.py)")
    p.add_argument("--split", default=d.split)
    p.add_argument("--out", default=None, help="output folder (default RUN/compare)")
    p.add_argument("--methods", nargs="+", default=list(d.methods), choices=METHODS)
    p.add_argument("--refine-rounds", type=int, default=d.refine_rounds)
    p.add_argument("--refine-passes", type=int, default=d.refine_passes)
    p.add_argument("--hypotheses", type=int, default=d.hypotheses, help="camera hypotheses the refinement starts from")
    p.add_argument("--predicted", type=int, default=d.predicted,
                   help="how many of those come from g (its camera, its twin, ...); the rest from a grid")
    p.add_argument("--refine-codes", choices=("mean", "predicted"), default=d.refine_codes,
                   help="the refinement's shape and texture codes start from the mean or from f's prediction")
    p.add_argument("--optimize-rounds", type=int, default=None, help="rounds of the test-time optimisation "
                   "(default: the RUN's)")
    p.add_argument("--render-size", type=int, default=None, help="mask-IoU render side (default: original size)")
    p.add_argument("--weights", default=None, help="amortised weights (default RUN/amortized/weights.pt)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--quiet", action="store_true")
    cli.add_common(p)
    return p


def compare_config(args: argparse.Namespace) -> CompareConfig:
    """The CompareConfig a ``compare.py`` command line asks for.

    Args:
        args: ``compare_parser().parse_args(argv)``.

    Returns:
        the settings of the comparison.
    """
    return CompareConfig(split=args.split, methods=tuple(args.methods), refine_rounds=args.refine_rounds,
                         refine_passes=args.refine_passes, hypotheses=args.hypotheses, predicted=args.predicted,
                         refine_codes=args.refine_codes, render_size=args.render_size,
                         optimize_overrides={} if args.optimize_rounds is None else {"rounds": args.optimize_rounds})


@cli.entry
def compare_main(argv: list[str] | None = None) -> int:
    """``cmfit-compare`` / ``scripts/compare.py``."""
    from learn.compare import compare, format_table

    a = compare_parser().parse_args(argv)
    cli.setup_logging(a.debug)
    result = compare(a.collection, a.run, a.out, compare_config(a), device=a.device, progress=not a.quiet,
                     weights=a.weights)
    print(format_table(result))
    print(json.dumps({m: r for m, r in result["methods"].items()}, indent=1))
    return 0
