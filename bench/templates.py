"""How long deformable.template.load_template takes on each third-party template (not a test).

tests/test_template.py checks what loading gives (vertex counts, homogenisation, the shrink-wrap's distances);
this prints the seconds each file takes, which depend on the machine and its load (about 1 to 3 s each on an
idle 2-core machine; the bad-file checks run before any of that work).

    .venv/bin/python bench/templates.py [--data ../shared/data] [--repeat 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.template import load_template  # noqa: E402
from fitter.synthetic.category_suite import find_data_dir  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None, help="third-party data folder (default: find_data_dir())")
    p.add_argument("--repeat", type=int, default=3, help="loads per template; the median is printed")
    a = p.parse_args(argv)
    data = a.data or find_data_dir()
    if data is None or not (data / "templates").is_dir():
        print("error: no third-party templates folder (../shared/data/templates or --data)", file=sys.stderr)
        return 2
    for path in sorted((data / "templates").iterdir()):
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the boot's axis warning; tests/test_template.py checks it
                t = load_template(path)
            times.append(time.perf_counter() - t0)
        print(f"{path.name:28s} {statistics.median(times):6.2f} s  {t.n_verts:5d} V  homogenised={t.homogenised}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
