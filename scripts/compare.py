#!/usr/bin/env python
"""Amortised vs test-time optimisation vs amortised + refinement on held-out images:
``compare.py COLLECTION --run RUN``.

The command lives in learn.commands.compare_main (installed as ``cmfit-compare``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learn.commands import compare_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
