#!/usr/bin/env python
"""Train the amortised f (shape, texture) and g (camera) on a fit RUN: ``amortize.py RUN [--epochs N]``.

The command lives in learn.commands.amortize_main (installed as ``cmfit-amortize``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learn.commands import amortize_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
