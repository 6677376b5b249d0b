#!/usr/bin/env python
"""Make masks/<id>.png for a folder of photos (white-background thresholding or GrabCut).

    python scripts/make_masks.py COLLECTION_OR_IMAGES_DIR --mode white|grabcut [--box x1,y1,x2,y2] [--out masks/]

Given a collection folder (with images/), masks go to COLLECTION/masks; given a folder of images, to the
sibling masks/ folder when it is called images/, else to DIR/masks. Unreadable images are reported and skipped.
Existing masks are kept unless --overwrite.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable import atomic  # noqa: E402
from fitter import cli  # noqa: E402
from fitter.collection import IMAGE_EXTENSIONS, CollectionError, read_image  # noqa: E402
from fitter.masks import grabcut_mask, white_background_mask  # noqa: E402


def _box(text: str) -> tuple[int, int, int, int]:
    try:
        x1, y1, x2, y2 = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--box wants x1,y1,x2,y2 in pixels, got '{text}'") from None
    if x2 <= x1 or y2 <= y1:
        raise argparse.ArgumentTypeError(f"--box needs x2 > x1 and y2 > y1, got '{text}'")
    return x1, y1, x2, y2


@cli.entry
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="a collection folder (with images/) or a folder of images")
    ap.add_argument("--mode", choices=("white", "grabcut"), required=True)
    ap.add_argument("--box", type=_box, default=None, help="GrabCut box x1,y1,x2,y2 (default: central box)")
    ap.add_argument("--margin", type=float, default=0.05, help="margin of the default GrabCut box")
    ap.add_argument("--iters", type=int, default=5, help="GrabCut iterations")
    ap.add_argument("--threshold", type=float, default=0.08, help="white mode: distance from white")
    ap.add_argument("--out", type=Path, default=None, help="output folder for <id>.png")
    ap.add_argument("--overwrite", action="store_true", help="replace existing masks")
    cli.add_common(ap)
    args = ap.parse_args(argv)

    src = args.source
    if not src.is_dir():
        raise cli.UsageError(f"{src}: not a folder")
    img_dir = src / "images" if (src / "images").is_dir() else src
    if args.out is not None:
        out = args.out
    elif img_dir != src or src.name == "images":
        out = img_dir.parent / "masks"
    else:
        out = src / "masks"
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


if __name__ == "__main__":
    sys.exit(main())
