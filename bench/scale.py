"""Scaling benchmark of the distributed fit (not a test): wall time per round and per instance, peak memory.

Fits synthetic collections of N instances (the first N of one generated collection, as splits ``nN``) with 1 and
P processes (gloo over loopback, ``fitter.distributed.launch_local``, one torch thread each) under the default
schedule's phases, shortened to ``--rounds`` rounds with the pruning after the first (so each phase is timed):

    init    the multiplex initialisation: K = 40 grid hypotheses, mask loss at 32 and 64 px (round -1 of the log)
    coarse  one coarse round: K = 12, 64 px, texture (round 0)
    fine    one fine round after pruning: K = 4, 128 px, texture and flip loss, plus a restart check (round 1)

and reports each phase's wall seconds (rank 0's, which includes waiting for the other ranks), the rasteriser's
share of the whole fit's wall time (forward and backward of its autograd function, timed around each call), the seconds per
instance of a whole default fit estimated from them (init + prune_round coarse + (rounds - prune_round) fine
rounds of the default FitConfig), every process's CPU seconds for the whole fit (on a loaded machine the wall
time of 2 processes may not fall: they share cores with other jobs; the CPU time is the work each did) and peak
resident memory (ru_maxrss). The machine is shared: the load is recorded with the figures.

It also computes (no fitting) how evenly the global mini-batches of a 6,000-instance collection split over P
ranks for both ``batch_order`` settings: every rank waits for the fullest at each shared step.

Each run appends a dated block (date, commit, command, machine, load, figures) to bench/results/scale.md.

    OMP_NUM_THREADS=1 .venv/bin/python bench/scale.py --sizes 50 100 200 400 --procs 1 2
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import multiprocessing
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from fitter.config import FitConfig  # noqa: E402
from fitter.distributed import launch_local  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "scale.md"
PHASES = {-1: "init", 0: "coarse", 1: "fine"}


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def bench_config(rounds: int) -> FitConfig:
    """The default schedule's phases: pruning after round 0, a restart check in round 1."""
    return FitConfig(rounds=rounds, prune_round=1, restart_every=1)


@contextlib.contextmanager
def rasterizer_timer():
    """Seconds spent in the soft rasteriser's forward and backward (either path), accumulated in the yielded dict."""
    from deformable import rasterizer, rasterizer_compiled
    spent = {"seconds": 0.0}
    classes = [rasterizer._SoftRasterFunction, rasterizer_compiled._CompiledSoftRasterFunction]
    saved = [(c, c.forward, c.backward) for c in classes]

    def timed(fn):
        def wrapper(*args):
            t = time.perf_counter()
            try:
                return fn(*args)
            finally:
                spent["seconds"] += time.perf_counter() - t
        return staticmethod(wrapper)

    for c, fwd, bwd in saved:
        c.forward, c.backward = timed(fwd), timed(bwd)
    try:
        yield spent
    finally:
        for c, fwd, bwd in saved:
            c.forward, c.backward = staticmethod(fwd), staticmethod(bwd)


def measure(collection: str, out: str, split: str, rounds: int, dist=None) -> dict:
    """One fit (run in each rank by launch_local): rank 0's seconds per logged round, the rasteriser's seconds and
    this process's peak RSS."""
    from fitter.run import fit_collection
    t0 = time.time()
    with rasterizer_timer() as raster:
        fit_collection(collection, out, bench_config(rounds), split=split, progress=False, report=False,
                       evaluate=False, write_instances=False, dist=dist)
    wall = time.time() - t0
    rounds = None
    if dist is None or dist.is_main:  # rank 0 wrote the RUN's log (the others return without waiting for it)
        history = [json.loads(x) for x in (Path(out) / "log.jsonl").read_text().splitlines()]
        rounds = {e["round"]: e["seconds"] for e in history}
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"wall": wall, "rounds": rounds, "maxrss_mb": ru.ru_maxrss / 1024.0, "cpu": ru.ru_utime + ru.ru_stime,
            "raster": raster["seconds"]}


def make_bench_collection(root: Path, n: int, sizes: list[int]) -> Path:
    """A synthetic collection of ``n`` instances with splits ``nN`` (its first N ids) for every N of ``sizes``."""
    from fitter.synthetic import SyntheticConfig, make_collection
    col = root / f"collection{n}"
    if not (col / "splits.json").exists() or "ready" not in json.loads((col / "splits.json").read_text()):
        make_collection(col, SyntheticConfig(n=n, n_test=0, seed=0), sheet=False)
        ids = sorted(p.stem for p in (col / "images").iterdir())
        splits = {f"n{m}": ids[:m] for m in sizes}
        splits["ready"] = ids
        (col / "splits.json").write_text(json.dumps(splits))
    return col


def full_fit_per_instance(phases: dict[str, float], n: int) -> float:
    """Seconds per instance of a whole default fit from the measured phases of one round each."""
    d = FitConfig()
    return (phases["init"] + d.prune_round * phases["coarse"] + (d.rounds - d.prune_round) * phases["fine"]) / n


def balance(n: int, batch: int, world: int, order: str, passes: int = 4) -> float:
    """Efficiency of the per-batch split: mean share / fullest rank's share of each global batch, over passes.

    Every rank waits for the fullest at each shared step, so this bounds the speed-up (rendering time taken as
    proportional to the rows rendered)."""
    from fitter.distributed import shard_bounds
    from fitter.optimize import stratified_batches
    edges = torch.tensor([shard_bounds(n, world, r)[1] for r in range(world)])
    work = full = 0.0
    for p in range(passes):
        g = torch.Generator().manual_seed(p)
        batches = stratified_batches(n, batch, g) if order == "stratified" else torch.randperm(n, generator=g).split(batch)
        for rows in batches:
            shares = torch.bincount(torch.bucketize(rows, edges, right=True), minlength=world)
            work += len(rows) / world
            full += float(shares.max())
    return work / full


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[50, 100, 200, 400],
                    help="collection sizes N (none: only the load-balance lines)")
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2], help="process counts P (1 thread each)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds fitted (2: one coarse, one fine)")
    ap.add_argument("--work", default=None, help="folder for the collection and RUNs (default: a temporary one)")
    ap.add_argument("--balance", type=int, nargs="*", default=[2, 4, 8, 16],
                    help="process counts for which the per-batch load balance of a 6,000-instance collection is "
                         "computed (no fitting)")
    ap.add_argument("--no-save", action="store_true", help="print only; do not append to bench/results/scale.md")
    a = ap.parse_args()
    torch.set_num_threads(1)
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(a.work) if a.work else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        if a.sizes:
            t = time.time()
            # in a child process: a rank's peak RSS (ru_maxrss) counts the memory of the process it was started
            # from, so the parent must stay small
            maker = multiprocessing.get_context("spawn").Process(target=make_bench_collection,
                                                                 args=(root, max(a.sizes), a.sizes))
            maker.start()
            maker.join()
            if maker.exitcode != 0:
                raise SystemExit(f"making the collection failed (exit code {maker.exitcode})")
            col = root / f"collection{max(a.sizes)}"
            print(f"collection of {max(a.sizes)} in {time.time() - t:.0f} s", flush=True)
        for n in a.sizes:
            for p in a.procs:
                if p > n:
                    continue
                res = launch_local(p, measure, str(col), str(root / f"run_n{n}_p{p}"), f"n{n}", a.rounds, threads=1)
                phases = {PHASES[r]: s for r, s in res[0]["rounds"].items() if r in PHASES}
                rss = ", ".join(f"{r['maxrss_mb']:.0f}" for r in res)
                cpu = ", ".join(f"{r['cpu']:.0f}" for r in res)
                per_round = " ".join(f"{k} {v:.1f} s" for k, v in phases.items())
                per_inst = " ".join(f"{k} {1000 * v / n:.0f} ms" for k, v in phases.items())
                line = (f"N={n} P={p}: per round {per_round}; per instance {per_inst}; whole default fit "
                        f"{full_fit_per_instance(phases, n):.2f} s/instance; wall {res[0]['wall']:.0f} s, CPU per process "
                        f"{cpu} s, rasteriser {100 * res[0]['raster'] / res[0]['wall']:.0f}% of rank 0's wall; "
                        f"peak RSS per process {rss} MB; load {_load()}")
                print(line, flush=True)
                lines.append(line)
    for order in ("random", "stratified"):
        if not a.balance:
            break
        cells = []
        for batch, what in ((24, "init"), (10, "coarse"), (15, "fine")):
            effs = ", ".join(f"P={p} {balance(6000, batch, p, order):.2f}" for p in a.balance)
            cells.append(f"{what} ({batch} instances/batch) {effs}")
        line = f"load balance of the per-batch split, N=6000, batch_order {order}: " + "; ".join(cells)
        print(line, flush=True)
        lines.append(line)
    if not a.no_save:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        cmd = " ".join(shlex.quote(x) for x in ["OMP_NUM_THREADS=1", ".venv/bin/python", "bench/scale.py", *sys.argv[1:]])
        head = (f"- {stamp}, commit {_git_commit()}, `{cmd}`, {os.cpu_count()} cores shared with other jobs, no GPU "
                f"({platform.processor() or platform.machine()}), torch {torch.__version__}, 1 thread per process, "
                f"load {_load()} at the end; wall seconds of rank 0")
        with open(RESULTS, "a") as f:
            if f.tell() == 0:
                f.write("# bench/scale.py results\n\nAppended by bench/scale.py; one block per run. Phases: init "
                        "(K=40, 32+64 px), coarse (one round, K=12, 64 px), fine (one round, K=4, 128 px, flip, "
                        "restart check); 'whole default fit' = init + 4 coarse + 28 fine rounds (FitConfig "
                        "defaults) per instance.\n\n")
            f.write(head + "\n" + "".join(f"  - {line}\n" for line in lines))
        print(f"appended to {RESULTS}")


if __name__ == "__main__":
    main()
