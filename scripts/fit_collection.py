#!/usr/bin/env python
"""Fit shape, texture and camera-multiplexes to a whole collection: ``fit_collection.py COLLECTION [--out RUN]``.

The command lives in fitter.commands.fit_main (installed as ``cmfit-fit``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.commands import fit_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
