"""The amortisation's floor (not a test): what the encoder's arithmetic alone costs a default training.

An epoch of ``scripts/amortize.py`` runs the networks forward and backward on every photo and on as many novel
views; ``bench/results/amortize.md`` finds the ResNet-18 encoder's forward and backward most of its time. This
benchmark counts the encoder's multiply-adds per sample (every conv and linear layer, from their output shapes),
times its forward + backward on a training batch at the default crop size and width, and multiplies out the
default training (``TrainConfig.epochs`` epochs of ``n`` photos plus ``novel_batch`` views per batch): the
seconds that no scheduling of the rest (renders, checkpoints, data) can go below at the measured speed.

    OMP_NUM_THREADS=1 .venv/bin/python bench/encoder.py --photos 100      # the demo's 100 training photos

A dated line (date, commit, command, machine, load, figures) is appended to bench/results/amortize.md.
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from learn.encoder import Encoder  # noqa: E402
from learn.train import TrainConfig  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "amortize.md"


def multiply_adds(model: torch.nn.Module, x: torch.Tensor) -> int:
    """Multiply-adds of one forward pass of ``model`` on ``x``: conv and linear layers (the rest is a few percent)."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        if isinstance(m, torch.nn.Conv2d):
            k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
            total += out.numel() * k
        elif isinstance(m, torch.nn.Linear):
            total += out.numel() * m.in_features

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    with torch.no_grad():
        model(x)
    for h in handles:
        h.remove()
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", type=int, default=100, help="training photos of the RUN (the demo: 100)")
    ap.add_argument("--repeats", type=int, default=5, help="timed forward + backward passes")
    ap.add_argument("--no-save", action="store_true", help="print only")
    a = ap.parse_args()
    cfg = TrainConfig()
    batch = cfg.batch_size + cfg.novel_batch
    enc = Encoder(cfg.size, cfg.width, 256).train()
    x = torch.rand(batch, 3, cfg.size, cfg.size)
    macs = multiply_adds(enc, x[:1])
    flops_step = 3 * 2 * macs * batch   # backward is about twice the forward
    enc(x).sum().backward()             # warm up
    t0 = time.perf_counter()
    for _ in range(a.repeats):
        enc.zero_grad(set_to_none=True)
        enc(x).sum().backward()
    step = (time.perf_counter() - t0) / a.repeats
    steps_per_epoch = math.ceil(a.photos / cfg.batch_size)
    floor = cfg.epochs * steps_per_epoch * step
    line = (f"encoder ResNet-18 width {cfg.width} at {cfg.size} px: {macs / 1e6:.0f} M multiply-adds per sample; "
            f"forward + backward of a batch of {batch} ({cfg.batch_size} photos + {cfg.novel_batch} views) "
            f"{1000 * step:.0f} ms = {flops_step / step / 1e9:.1f} GFLOP/s on {torch.get_num_threads()} thread(s); "
            f"a default training ({cfg.epochs} epochs x {steps_per_epoch} batches for {a.photos} photos) spends "
            f"{floor / 60:.1f} min in the encoder alone")
    print(line)
    if not a.no_save:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        cmd = " ".join(shlex.quote(v) for v in [".venv/bin/python", "bench/encoder.py", *sys.argv[1:]])
        load = " ".join(f"{v:.2f}" for v in os.getloadavg())
        with open(RESULTS, "a") as f:
            f.write(f"- {stamp}, commit {commit}, `OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')} {cmd}`, "
                    f"{platform.machine()}, {os.cpu_count()} cores, no GPU, torch {torch.__version__}, load {load}: "
                    f"{line}.\n")
        print(f"appended to {RESULTS}")


if __name__ == "__main__":
    main()
