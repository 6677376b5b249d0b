#!/usr/bin/env python
"""Make masks/<id>.png for a folder of photos: ``make_masks.py COLLECTION_OR_IMAGES_DIR --mode white|grabcut``.

The command lives in fitter.commands.masks_main (installed as ``cmfit-masks``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.commands import masks_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
