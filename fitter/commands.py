"""The fitter's command lines: ``cmfit-fit``, ``cmfit-evaluate``, ``cmfit-masks`` and ``cmfit-synthetic``.

``scripts/fit_collection.py``, ``scripts/evaluate.py``, ``scripts/make_masks.py`` and ``scripts/make_synthetic.py``
call these ``main`` functions (the README's commands); ``pyproject.toml`` installs them as console scripts. Each
command is a parser, a function from the parsed arguments to the settings (tested without running anything,
tests/test_cli.py) and a ``main``. One rule for every option file: a ``--config`` file replaces the defaults and
the options typed on the command line replace it (:func:`fitter.cli.given`).

The heavy modules (torch, the fitter) are imported inside the ``main`` functions so that ``--help`` is quick.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from deformable.cameras import check_focal
from deformable.frame import AXES, TemplateFrame
from fitter import cli
from fitter.config import FitConfig

__all__ = [
    "evaluate_main",
    "evaluate_parser",
    "fit_config",
    "fit_main",
    "fit_parser",
    "masks_main",
    "masks_parser",
    "synthetic_camera",
    "synthetic_main",
    "synthetic_parser",
]

SUPPRESS = argparse.SUPPRESS


# ----------------------------------------------------------------------------------------------------------------
# cmfit-fit (scripts/fit_collection.py)
# ----------------------------------------------------------------------------------------------------------------
FIT_DOC = ("Fit shape, texture and camera-multiplexes to a whole collection: "
           "``fit_collection.py COLLECTION [--out RUN]``. Under ``torchrun --nproc_per_node=P`` (and "
           "``--nnodes``/``--rdzv-endpoint`` across machines) the instances are sharded over the P processes "
           "(gloo on CPU, nccl with ``--device cuda``); see the README's Scaling out.")

# command-line destination -> FitConfig field, for the options that are plain config fields
_FIT_FIELDS = {"up": "up", "forward": "forward", "grid": "grid", "elevation": "elevation", "size": "size",
               "rounds": "rounds", "refit_rounds": "refit_rounds", "seed": "seed", "prune": "prune_to", "texture": "texture",
               "free_texture": "free_texture", "restarts": "restarts", "batch_order": "batch_order",
               "roll": "init_max_roll", "focal": "focal"}


def parse_focal(text: str) -> float:
    """``--focal``: the photos' focal length in pixels of the original images, a finite number above 0."""
    try:
        return check_focal(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--focal expects a focal length in pixels (a number above 0), got {text!r}")


def parse_grid(text: str) -> tuple[int, int]:
    try:
        a, e = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--grid expects AZxEL such as 8x5, got {text!r}")
    return a, e


def parse_roll(text: str) -> float | None:
    """``--roll``: ``auto`` (None: decided from the masks) or degrees, 0 to 180."""
    if text.strip().lower() == "auto":
        return None
    try:
        roll = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--roll expects auto or degrees (0 to 180), got {text!r}")
    if not 0 <= roll <= 180:
        raise argparse.ArgumentTypeError(f"--roll must be auto or 0 to 180 degrees, got {text}")
    return roll


def fit_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/fit_collection.py``; options that are FitConfig fields are absent from the
    parsed arguments unless typed (their defaults are FitConfig's or the ``--config`` file's)."""
    d = FitConfig()
    p = argparse.ArgumentParser(description=FIT_DOC,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("collection", help="folder layout (images/, masks/, template.obj, ...) or a CUB root with cachedir/")
    p.add_argument("--out", default=None, help="RUN folder (default: COLLECTION/../<name>_run)")
    p.add_argument("--template", default=None, help="template mesh (default: COLLECTION/template.*)")
    p.add_argument("--config", default=None, help="JSON file of FitConfig fields (e.g. configs/quality.json); "
                   "command-line options below override it")
    p.add_argument("--up", choices=AXES, default=SUPPRESS,
                   help=f"the template file's up axis (default {d.up}, or the --config file's)")
    p.add_argument("--forward", choices=AXES, default=SUPPRESS,
                   help=f"the template file's forward axis: towards the head / front (default {d.forward})")
    p.add_argument("--cameras", type=int, default=None, help="hypotheses per instance; 1 = no multiplex (CMR-nokp). "
                   f"Default {d.n_cameras} = the {d.grid[0]}x{d.grid[1]} grid")
    p.add_argument("--grid", type=parse_grid, default=SUPPRESS,
                   help="multiplex grid AZxEL (8x1 with --elevation 20 for cars)")
    p.add_argument("--elevation", type=float, default=SUPPRESS, help="fixed grid elevation in degrees")
    p.add_argument("--roll", type=parse_roll, default=SUPPRESS, metavar="auto|DEGREES",
                   help="start each grid view at the in-plane roll, within +-DEGREES, whose template silhouette "
                        "best matches the mask, for objects tilted in their images; 0: the unrolled grid (default "
                        "auto: 60 when the masks look tilted, else 0)")
    p.add_argument("--focal", type=parse_focal, default=SUPPRESS, metavar="PIXELS",
                   help="the photos' focal length in pixels of the original images: perspective cameras for "
                        "close-range photos (default: weak perspective; docs/conventions.md#perspective)")
    p.add_argument("--prune", type=int, default=SUPPRESS,
                   help=f"hypotheses kept after pruning (default {d.prune_to}; at least 1)")
    p.add_argument("--size", type=int, default=SUPPRESS, help=f"final fitting resolution in pixels (default {d.size})")
    p.add_argument("--rounds", type=int, default=SUPPRESS, help=f"alternation rounds (default {d.rounds})")
    p.add_argument("--refit-rounds", type=int, default=SUPPRESS,
                   help="rounds of a second schedule that learns the shape again from the template under each "
                        f"instance's winning camera (default {d.refit_rounds}; 0: none; with --resume, refits a "
                        "finished RUN)")
    p.add_argument("--batch-order", choices=("random", "stratified"), default=SUPPRESS,
                   help=f"mini-batches from a uniform permutation or one instance of each stratum of the collection "
                        f"per batch: even shares for the processes of a distributed run (default {d.batch_order})")
    p.add_argument("--split", default=None, help="train|test|all (default: train if splits.json exists, else all)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--seed", type=int, default=SUPPRESS, help=f"default {d.seed}")
    p.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    p.add_argument("--texture", action=argparse.BooleanOptionalAction, default=SUPPRESS,
                   help="the texture losses; --no-texture: mask loss only (U-CMR noTex)")
    p.add_argument("--free-texture", action=argparse.BooleanOptionalAction, default=SUPPRESS,
                   help="per-instance UV images without the shared basis")
    p.add_argument("--restarts", action=argparse.BooleanOptionalAction, default=SUPPRESS,
                   help="nlopt restarts (--no-restarts disables them)")
    p.add_argument("--no-instances", action="store_true", help="skip writing instances/<id>.obj")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--file-meshes", action="store_true",
                   help="also write the template file's own mesh deformed as each fit (model/mean_file.obj, "
                        "instances_file/) when the fit worked on its shrink-wrap")
    p.add_argument("--keep-implausible", action="store_true",
                   help="fit instances whose mask looks wrong (inverted, all-object, a photo, a few pixels) instead "
                        "of skipping them; they are still warned about")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(p)
    return p


def fit_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> FitConfig:
    """The FitConfig a ``fit_collection.py`` command line asks for: FitConfig's defaults, replaced by the
    ``--config`` file's values, replaced by the options typed.

    Args:
        args: ``fit_parser().parse_args(argv)``.
        parser: the parser, whose ``error`` reports a bad combination of options (exit status 2).

    Returns:
        the settings of the fit.
    """
    if getattr(args, "refit_rounds", 0) < 0:
        parser.error(f"--refit-rounds must be at least 0, got {args.refit_rounds}")
    for name in ("rounds", "size", "prune"):
        v = getattr(args, name, None)
        if v is not None and v < 1:  # 0 would silently mean "no pruning" / "no rounds"
            parser.error(f"--{name} must be at least 1, got {v}")
    cfg = cli.config_from_file(args.config, FitConfig.from_json) if args.config else FitConfig()
    options = cli.given(args, _FIT_FIELDS)
    if "grid" in options:
        cfg.grid = options["grid"]
    if args.cameras is not None:
        # --cameras 1 is a preset (CMR-nokp); options typed beside it (--prune, --restarts) still win below
        if args.cameras == 1:
            cfg.grid, cfg.prune_to, cfg.restarts = (1, 1), 1, False
        elif args.cameras != cfg.n_cameras:
            parser.error(f"--cameras {args.cameras} does not match the grid {cfg.grid[0]}x{cfg.grid[1]}; use --grid")
    for name, value in options.items():
        if name != "grid":
            setattr(cfg, name, value)
    try:
        cfg.template_frame
    except ValueError as e:
        parser.error(f"--up {cfg.up} --forward {cfg.forward}: {e}")
    return cfg


@cli.entry
def fit_main(argv: list[str] | None = None) -> int:
    """``cmfit-fit`` / ``scripts/fit_collection.py``."""
    from fitter.distributed import process_group
    from fitter.run import fit_collection

    p = fit_parser()
    a = p.parse_args(argv)
    cfg = fit_config(a, p)
    out = Path(a.out) if a.out else Path(a.collection).resolve().parent / (Path(a.collection).resolve().name + "_run")
    with process_group(a.device) as dist:              # a process group when launched by torchrun, else None
        cli.setup_logging(a.debug, quiet=dist is not None and not dist.is_main)  # rank 0 speaks for the run
        summary = fit_collection(a.collection, out, cfg, template=a.template, split=a.split,
                                 device=a.device if dist is None else str(dist.device), resume=a.resume,
                                 write_instances=not a.no_instances, report=not a.no_report, progress=not a.quiet,
                                 keep_implausible=a.keep_implausible, file_meshes=a.file_meshes, dist=dist)
    if dist is None or dist.is_main:
        print(json.dumps(summary, indent=2))
        print(f"wrote {out}")
    return 0


# ----------------------------------------------------------------------------------------------------------------
# cmfit-evaluate (scripts/evaluate.py)
# ----------------------------------------------------------------------------------------------------------------
EVALUATE_DOC = """Evaluate a fitted run against a collection's ground truth (docs/conventions.md#metrics).

    python scripts/evaluate.py RUN COLLECTION [--split test|train|all] [--out metrics.json]

Reads RUN/cameras.json and RUN/instances/<id>.obj, the collection's cameras.json (or CUB SfM), masks,
keypoints (keypoints.json or CUB parts: keypoint-transfer PCK) and gt/<id>.obj; prints a summary and
optionally writes every number as JSON. See fitter/results/evaluate.py.
"""


def evaluate_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/evaluate.py``."""
    ap = argparse.ArgumentParser(description=EVALUATE_DOC.splitlines()[0])
    ap.add_argument("run", type=Path, help="run folder written by fit_collection.py (cameras.json, instances/)")
    ap.add_argument("collection", type=Path, help="collection folder with ground truth (cameras.json, masks/, gt/)")
    ap.add_argument("--split", default="all", choices=["test", "train", "all"],
                    help="instances to evaluate (splits.json / CUB split files); default all")
    ap.add_argument("--out", type=Path, default=None, help="write the metrics as JSON here")
    ap.add_argument("--render-size", type=int, default=None,
                    help="silhouette render side for the mask IoU (default: the original image resolution)")
    ap.add_argument("--samples", type=int, default=4000, help="surface samples per mesh for the shape error")
    ap.add_argument("--pck-alpha", type=float, default=0.1,
                    help="keypoint-transfer threshold as a fraction of the target's box size (default 0.1: PCK@0.1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(ap)
    return ap


@cli.entry
def evaluate_main(argv: list[str] | None = None) -> int:
    """``cmfit-evaluate`` / ``scripts/evaluate.py``."""
    from deformable import atomic
    from fitter.results.evaluate import evaluate_run, format_report
    from fitter.results.outputs import finite_json

    args = evaluate_parser().parse_args(argv)
    result = evaluate_run(args.run, args.collection, args.split, render_size=args.render_size,
                          n_samples=args.samples, progress=not args.quiet, pck_alpha=args.pck_alpha)
    print(format_report(result))
    if args.out is not None:
        atomic.write_json(args.out, finite_json(result), indent=1)
        print(f"wrote {args.out}")
    return 0


# ----------------------------------------------------------------------------------------------------------------
# cmfit-masks (scripts/make_masks.py)
# ----------------------------------------------------------------------------------------------------------------
MASKS_DOC = """Make masks/<id>.png for a folder of photos (white-background thresholding or GrabCut).

    python scripts/make_masks.py COLLECTION_OR_IMAGES_DIR --mode white|grabcut [--box x1,y1,x2,y2] [--out masks/]

Given a collection folder (with images/), masks go to COLLECTION/masks; given a folder of images, to the
sibling masks/ folder when it is called images/, else to DIR/masks. Unreadable images are reported and skipped.
Existing masks are kept unless --overwrite.
"""


def _box(text: str) -> tuple[int, int, int, int]:
    try:
        x1, y1, x2, y2 = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--box wants x1,y1,x2,y2 in pixels, got '{text}'") from None
    if x2 <= x1 or y2 <= y1:
        raise argparse.ArgumentTypeError(f"--box needs x2 > x1 and y2 > y1, got '{text}'")
    return x1, y1, x2, y2


def masks_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/make_masks.py``."""
    ap = argparse.ArgumentParser(description=MASKS_DOC,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="a collection folder (with images/) or a folder of images")
    ap.add_argument("--mode", choices=("white", "grabcut"), required=True)
    ap.add_argument("--box", type=_box, default=None, help="GrabCut box x1,y1,x2,y2 (default: central box)")
    ap.add_argument("--margin", type=float, default=0.05, help="margin of the default GrabCut box")
    ap.add_argument("--iters", type=int, default=5, help="GrabCut iterations")
    ap.add_argument("--threshold", type=float, default=0.08, help="white mode: distance from white")
    ap.add_argument("--out", type=Path, default=None, help="output folder for <id>.png")
    ap.add_argument("--overwrite", action="store_true", help="replace existing masks")
    cli.add_common(ap)
    return ap


def masks_folders(source: Path, out: Path | None) -> tuple[Path, Path]:
    """The images folder a ``make_masks.py SOURCE`` reads and the folder it writes masks to.

    Raises:
        UsageError when SOURCE is not a folder.
    """
    if not source.is_dir():
        raise cli.UsageError(f"{source}: not a folder")
    img_dir = source / "images" if (source / "images").is_dir() else source
    if out is not None:
        return img_dir, out
    if img_dir != source or source.name == "images":
        return img_dir, img_dir.parent / "masks"
    return img_dir, source / "masks"


@cli.entry
def masks_main(argv: list[str] | None = None) -> int:
    """``cmfit-masks`` / ``scripts/make_masks.py``."""
    import cv2
    import numpy as np

    from deformable import atomic
    from fitter.inputs.collection import IMAGE_EXTENSIONS, CollectionError, read_image
    from fitter.inputs.masks import grabcut_mask, white_background_mask

    args = masks_parser().parse_args(argv)
    img_dir, out = masks_folders(args.source, args.out)
    files = sorted(p for p in img_dir.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise cli.UsageError(f"{img_dir}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    out.mkdir(parents=True, exist_ok=True)

    written, kept, failed = 0, 0, []
    for p in files:
        dst = out / f"{p.stem}.png"
        if dst.exists() and not args.overwrite:
            kept += 1
            continue
        try:
            image = read_image(p)
            if args.mode == "white":
                mask = white_background_mask(image, threshold=args.threshold)
            else:
                mask = grabcut_mask(image, box=args.box, iters=args.iters, margin=args.margin)
        except (CollectionError, ValueError, cv2.error) as e:
            msg = str(e) if str(p) in str(e) else f"{p}: {e}"
            print(f"skipping {msg}", file=sys.stderr)
            failed.append(p)
            continue
        if not mask.any():
            print(f"skipping {p}: no object found (try another --mode, --threshold or --box)", file=sys.stderr)
            failed.append(p)
            continue
        ok, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
        try:
            if not ok:
                raise OSError("PNG encoding failed")
            atomic.write_bytes(dst, png.tobytes())  # a kill mid-write must not leave a torn mask in the collection
        except OSError as e:
            print(f"skipping {p}: cannot write {dst} ({e})", file=sys.stderr)
            failed.append(p)
            continue
        written += 1
    print(f"{written} masks written to {out}, {kept} existing kept, {len(failed)} skipped")
    return 0 if written + kept > 0 else 1


# ----------------------------------------------------------------------------------------------------------------
# cmfit-synthetic (scripts/make_synthetic.py)
# ----------------------------------------------------------------------------------------------------------------
SYNTHETIC_DOC = """Write the built-in synthetic category (the embedded demo) as a folder-layout collection with ground \
truth.

    python scripts/make_synthetic.py OUT --n 120 --test 20 --seed 0
    python scripts/make_synthetic.py OUT --cameras-from ../shared/data/cub_sfm/anno_train.mat
    python scripts/make_synthetic.py OUT --template my_mesh.obj
    python scripts/make_synthetic.py OUT --up y --forward z       # written in a y-up frame, as many OBJ files are

See fitter/synthetic/writer.py for what is written.
"""


def synthetic_parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/make_synthetic.py``."""
    p = argparse.ArgumentParser(description=SYNTHETIC_DOC,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="output folder")
    p.add_argument("--n", type=int, default=120, help="number of instances")
    p.add_argument("--test", type=int, default=None,
                   help="hold out the last TEST instances as the test split (default min(20, n // 6))")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras-from", type=Path, default=None, help="CMR SfM .mat file to draw real rotations from")
    p.add_argument("--template", type=Path, default=None, help="build the category on this mesh instead of the bird")
    p.add_argument("--size", type=int, nargs="+", default=None, metavar="PX",
                   help="image size: 'W H' (fixed) or 'WMIN WMAX HMIN HMAX' (default 220 320 180 280)")
    p.add_argument("--modes", type=int, default=6, help="number of morphable-model modes")
    p.add_argument("--no-sheet", action="store_true", help="skip contact_sheet.png")
    p.add_argument("--up", choices=AXES, default="z",
                   help="the frame the collection is written in (and --template's): its up axis")
    p.add_argument("--forward", choices=AXES, default="-y", help="... and its forward axis (towards the head)")
    cli.add_common(p)
    return p


def synthetic_camera(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """The CameraDistribution of a ``make_synthetic.py`` command line (``--size``)."""
    from fitter.synthetic import CameraDistribution

    size = args.size
    if size is None:
        return CameraDistribution()
    if len(size) not in (2, 4):
        parser.error("--size takes 2 (W H) or 4 (WMIN WMAX HMIN HMAX) integers")
    if min(size) < 16:
        parser.error("--size: images must be at least 16 pixels")
    if len(size) == 2:
        return CameraDistribution(width=(size[0], size[0]), height=(size[1], size[1]))
    return CameraDistribution(width=(size[0], size[1]), height=(size[2], size[3]))


@cli.entry
def synthetic_main(argv: list[str] | None = None) -> int:
    """``cmfit-synthetic`` / ``scripts/make_synthetic.py``."""
    from fitter import synthetic
    from fitter.synthetic.category_suite import write_in_frame
    from fitter.inputs.thirdparty import write_reoriented_mesh

    p = synthetic_parser()
    a = p.parse_args(argv)
    cam = synthetic_camera(a, p)
    for f, what in ((a.cameras_from, "--cameras-from"), (a.template, "--template")):
        if f is not None and not f.is_file():
            p.error(f"{what}: {f} is not a file")
    try:
        frame = TemplateFrame(a.up, a.forward)
    except ValueError as e:
        p.error(str(e))
    template = a.template
    if template is not None and not frame.is_default:  # the generator works in cmfit's frame
        template = a.out / "_template_in_cmfit_frame.obj"
        write_reoriented_mesh(a.template, template, frame.rotation)
    try:
        n_test = min(20, a.n // 6) if a.test is None else a.test
        cfg = synthetic.SyntheticConfig(n=a.n, n_test=n_test, seed=a.seed, camera=cam, n_modes=a.modes,
                                        cameras_from=str(a.cameras_from) if a.cameras_from else None,
                                        template=str(template) if template else None)
    except ValueError as e:
        p.error(str(e))
    res = synthetic.make_collection(a.out, cfg, sheet=not a.no_sheet)  # a bad template or SfM file: a cli error
    write_in_frame(a.out, frame)
    if template is not None and template != a.template:
        template.unlink(missing_ok=True)
    s = res["seconds"]
    print(f"wrote {len(res['ids'])} instances to {res['out']} in {s['total']:.1f} s "
          f"(category {s['category']:.1f}, sample {s['sample']:.1f}, render {s['render']:.1f}, write {s['write']:.1f})")
    return 0
