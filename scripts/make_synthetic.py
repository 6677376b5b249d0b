#!/usr/bin/env python
"""Write the built-in synthetic category (the embedded demo) as a folder-layout collection with ground truth.

    python scripts/make_synthetic.py OUT --n 120 --test 20 --seed 0
    python scripts/make_synthetic.py OUT --cameras-from ../shared/data/cub_sfm/anno_train.mat
    python scripts/make_synthetic.py OUT --template my_mesh.obj
    python scripts/make_synthetic.py OUT --up y --forward z       # written in a y-up frame, as many OBJ files are

See fitter/synthetic.py for what is written.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.frame import AXES, TemplateFrame  # noqa: E402
from fitter import cli  # noqa: E402
from fitter.category_suite import write_in_frame  # noqa: E402
from fitter.synthetic import CameraDistribution, SyntheticConfig, make_collection  # noqa: E402
from fitter.thirdparty import write_reoriented_mesh  # noqa: E402


@cli.entry
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    a = p.parse_args(argv)
    cam = CameraDistribution()
    if a.size is not None:
        if len(a.size) == 2:
            cam = CameraDistribution(width=(a.size[0], a.size[0]), height=(a.size[1], a.size[1]))
        elif len(a.size) == 4:
            cam = CameraDistribution(width=(a.size[0], a.size[1]), height=(a.size[2], a.size[3]))
        else:
            p.error("--size takes 2 (W H) or 4 (WMIN WMAX HMIN HMAX) integers")
        if min(a.size) < 16:
            p.error("--size: images must be at least 16 pixels")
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
        cfg = SyntheticConfig(n=a.n, n_test=n_test, seed=a.seed, camera=cam, n_modes=a.modes,
                              cameras_from=str(a.cameras_from) if a.cameras_from else None,
                              template=str(template) if template else None)
    except ValueError as e:
        p.error(str(e))
    res = make_collection(a.out, cfg, sheet=not a.no_sheet)  # a bad template or SfM file: a cli error naming it
    write_in_frame(a.out, frame)
    if template is not None and template != a.template:
        template.unlink(missing_ok=True)
    s = res["seconds"]
    print(f"wrote {len(res['ids'])} instances to {res['out']} in {s['total']:.1f} s "
          f"(category {s['category']:.1f}, sample {s['sample']:.1f}, render {s['render']:.1f}, write {s['write']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
