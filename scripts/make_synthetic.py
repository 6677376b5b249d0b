#!/usr/bin/env python
"""Write the built-in synthetic category as a collection with ground truth: ``make_synthetic.py OUT [--n N]``.

The command lives in fitter.commands.synthetic_main (installed as ``cmfit-synthetic``); this file runs it from a
checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter.commands import synthetic_main as main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
