#!/usr/bin/env python
"""Evaluate a fitted run against a collection's ground truth:
``evaluate.py RUN COLLECTION [--split S] [--out metrics.json]``.

The command lives in fitter.commands.evaluate_main (installed as ``cmfit-evaluate``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.commands import evaluate_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
