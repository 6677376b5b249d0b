#!/usr/bin/env python
"""Predict shape, texture and camera from one photo with the amortised f and g: ``predict.py IMAGE --run RUN``.

The command lives in learn.commands.predict_main (installed as ``cmfit-predict``); this file runs it from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learn.commands import predict_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
