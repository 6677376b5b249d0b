"""Benchmark of deformable.rasterizer.soft_rasterize (not a test).

Renders the 1280-face icosphere (trimesh.creation.icosphere(3)), smoothly deformed and scaled to fill about
80 % of the image, under B random rotations, and prints the median ms per render for the forward pass and for
forward + backward (loss = MSE to a target; gradients to the vertices and, when textured, the textures),
plus the pixel-face pairs kept per render, for the compiled C++ kernel and / or the pure-torch path
(``--backend``). The forward + backward time is also given as a multiple of the arithmetic limit: the pairs
kept times ~300 flops per pair, at the FMA peak of the threads used (``--peak-gflops`` per thread; 67.5 is
2 FMA x 8 lanes x 2 flops x ~2.1 GHz, what an AVX2 loop of independent FMAs reaches here).

Each run appends dated lines (date, git commit, command, machine, load, figures) to bench/results/render.md
(``--no-save`` to skip).

    .venv/bin/python bench/render.py --threads 2 --sizes 128 --batches 16 40 --backend both
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import provenance  # noqa: E402
from deformable import rasterizer
from deformable.cameras import NDCCameras, random_rotation_quats
from deformable.rasterizer import soft_rasterize

RESULTS = Path(__file__).resolve().parent / "results" / "render.md"
FLOPS_PER_PAIR = 300  # forward + backward, per kept pixel-face pair (silhouette)


def bench_mesh(batch: int, dtype: torch.dtype = torch.float32, seed: int = 0):
    """(B, V, 3) NDC vertices of a smoothly deformed icosphere under B random views, and its (F, 3) faces."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    v = torch.tensor(mesh.vertices, dtype=torch.float64)
    faces = torch.tensor(mesh.faces, dtype=torch.long)
    x, y, z = v.unbind(-1)
    v = v * (1 + 0.15 * torch.sin(3 * x) * torch.cos(2 * y) + 0.1 * torch.sin(4 * z))[:, None]
    v = v / v.norm(dim=-1).max()
    g = torch.Generator().manual_seed(seed)
    q = random_rotation_quats(batch, g, dtype=torch.float64)
    s = torch.full((batch,), 0.8, dtype=torch.float64)
    t = torch.zeros(batch, 2, dtype=torch.float64)
    return NDCCameras(s, t, q).project(v).to(dtype), faces


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def time_render(verts, faces, size, sigma, textures, backward: bool, reps: int, warmup: int = 1, cull: bool = False,
                given_grads: bool = False):
    """Median wall and process-CPU seconds of one call (forward, or forward + backward), and the pairs kept.

    given_grads: backward from fixed upstream gradients of the images (the renderer alone) instead of from an
    MSE loss (whose own torch ops are then part of the time).
    """
    g = torch.Generator().manual_seed(0)
    target_a = torch.rand(verts.shape[0], size, size, generator=g, dtype=verts.dtype)
    up_a = torch.randn(verts.shape[0], size, size, generator=g, dtype=verts.dtype)
    up_c = None if textures is None else torch.randn(verts.shape[0], size, size, textures.shape[-1], generator=g,
                                                     dtype=verts.dtype)
    walls, cpus, pairs = [], [], 0
    for k in range(warmup + reps):
        v = verts.detach().requires_grad_(backward)
        tex = None if textures is None else textures.detach().requires_grad_(backward)
        c0, t0 = _cpu_seconds(), time.perf_counter()
        out = soft_rasterize(v, faces, size, sigma=sigma, face_textures=tex, cull_backfaces=cull)
        if backward and given_grads:
            torch.autograd.backward([out.alpha] + ([] if out.rgb is None else [out.rgb]),
                                    [up_a] + ([] if out.rgb is None else [up_c]))
        elif backward:
            loss = ((out.alpha - target_a) ** 2).mean()
            if out.rgb is not None:
                loss = loss + (out.rgb ** 2).mean()
            loss.backward()
        dt, dc = time.perf_counter() - t0, _cpu_seconds() - c0
        pairs = out.pairs
        if k >= warmup:
            walls.append(dt)
            cpus.append(dc)
    return statistics.median(walls), statistics.median(cpus), pairs


def _set_backend(name: str) -> None:
    os.environ["CMFIT_RASTERIZER"] = name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 40])
    ap.add_argument("--sigma", type=float, default=1e-4)
    ap.add_argument("--texels", type=int, default=6, help="T: T*T texels per face")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--cull-backfaces", action="store_true", help="skip faces turned away (what the fitter uses)")
    ap.add_argument("--modes", nargs="+", default=["silhouette", "textured"], choices=["silhouette", "textured"])
    ap.add_argument("--backend", default="both", choices=["compiled", "torch", "both"],
                    help="compiled C++ kernel, pure-torch path, or both (same inputs, one after the other)")
    ap.add_argument("--peak-gflops", type=float, default=67.5, help="FMA peak per thread, for the limit ratio")
    ap.add_argument("--no-save", action="store_true", help="do not append to bench/results/render.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = torch.float64 if args.float64 else torch.float32
    backends = ["compiled", "torch"] if args.backend == "both" else [args.backend]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {dtype}, sigma {args.sigma}, "
          f"median of {args.reps} (3x that for B=1); ms per render (call / B): wall clock, and in brackets "
          f"the process CPU time (all threads), which a loaded machine inflates less; {provenance.load()}")
    for b in backends:
        _set_backend(b)
        print(f"  {b}: {rasterizer.backend(torch.device('cpu'), dtype)}")
    print("fwd+bwd: with an MSE loss; render only: backward from given image gradients (no loss ops); "
          "x limit: render-only fwd+bwd over the arithmetic limit")
    print(f"{'mode':10s} {'S':>4s} {'B':>3s} {'backend':>8s} {'fwd ms':>15s} {'fwd+bwd ms':>15s} "
          f"{'render only':>15s} {'pairs/render':>13s} {'x limit':>8s}")
    lines = []
    for mode in args.modes:
        for size in args.sizes:
            for batch in args.batches:
                verts, faces = bench_mesh(batch, dtype)
                tex = None
                if mode == "textured":
                    tex = torch.rand(batch, faces.shape[0], args.texels ** 2, 3, dtype=dtype)
                reps = args.reps if batch > 1 else 3 * args.reps
                for b in backends:
                    _set_backend(b)
                    tf, cf, pairs = time_render(verts, faces, size, args.sigma, tex, False, reps,
                                                cull=args.cull_backfaces)
                    tb, cb, _ = time_render(verts, faces, size, args.sigma, tex, True, reps, cull=args.cull_backfaces)
                    tr, cr, _ = time_render(verts, faces, size, args.sigma, tex, True, reps, cull=args.cull_backfaces,
                                            given_grads=True)
                    limit = pairs / batch * FLOPS_PER_PAIR / (args.peak_gflops * 1e9 * args.threads)  # s / render
                    ratio = (tr / batch) / limit if limit > 0 else float("nan")
                    fwd = f"{1e3 * tf / batch:.2f} ({1e3 * cf / batch:.2f})"
                    both = f"{1e3 * tb / batch:.2f} ({1e3 * cb / batch:.2f})"
                    rend = f"{1e3 * tr / batch:.2f} ({1e3 * cr / batch:.2f})"
                    print(f"{mode:10s} {size:4d} {batch:3d} {b:>8s} {fwd:>15s} {both:>15s} {rend:>15s} "
                          f"{pairs / batch:13.0f} {ratio:7.1f}x", flush=True)
                    lines.append(f"{mode} S={size} B={batch} {b}: fwd {fwd} ms, fwd+bwd {both} ms (MSE loss), "
                                 f"render-only fwd+bwd {rend} ms, {pairs / batch:.0f} pairs/render, render-only "
                                 f"{ratio:.1f}x the arithmetic limit ({1e3 * limit:.3f} ms)")
    if not args.no_save:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
        cmd = " ".join(shlex.quote(a) for a in [".venv/bin/python", "bench/render.py", *sys.argv[1:]])
        rev = provenance.commit(("deformable", "bench/render.py"))
        head = (f"- {stamp}, commit {rev}, `{cmd}`, 2 cores, no GPU ({platform.processor() or platform.machine()}), "
                f"{provenance.load()} at the end, torch {torch.__version__}, {args.threads} threads, {str(dtype)[6:]}; "
                f"ms per render, wall (process CPU)")
        with open(RESULTS, "a") as f:
            if f.tell() == 0:
                f.write("# bench/render.py results\n\nAppended by bench/render.py; one block per run.\n\n")
            f.write(head + "\n" + "".join(f"  - {line}\n" for line in lines))
        print(f"appended to {RESULTS}")


if __name__ == "__main__":
    main()
