"""Benchmark of deformable.rasterizer.soft_rasterize (not a test).

Renders the 1280-face icosphere (trimesh.creation.icosphere(3)), smoothly deformed and scaled to fill about
80 % of the image, under B random rotations, and prints the median ms per render for the forward pass and for
forward + backward (loss = MSE to a target; gradients to the vertices and, when textured, the textures),
plus the pixel-face pairs kept per render.

    .venv/bin/python bench/render.py --threads 2
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch
import trimesh

from deformable.cameras import project, random_rotation_quats
from deformable.rasterizer import soft_rasterize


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
    return project(v, s, t, q).to(dtype), faces


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def time_render(verts, faces, size, sigma, textures, backward: bool, reps: int, warmup: int = 1, cull: bool = False):
    """Median wall and process-CPU seconds of one call (forward, or forward + backward), and the pairs kept."""
    target_a = torch.rand(verts.shape[0], size, size, dtype=verts.dtype)
    walls, cpus, pairs = [], [], 0
    for k in range(warmup + reps):
        v = verts.detach().requires_grad_(backward)
        tex = None if textures is None else textures.detach().requires_grad_(backward)
        c0, t0 = _cpu_seconds(), time.perf_counter()
        out = soft_rasterize(v, faces, size, sigma=sigma, face_textures=tex, cull_backfaces=cull)
        if backward:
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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = torch.float64 if args.float64 else torch.float32
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {dtype}, sigma {args.sigma}, "
          f"median of {args.reps} (3x that for B=1); ms per render (call / B): wall clock, and in brackets "
          f"the process CPU time (all threads), which a loaded machine inflates less")
    print(f"{'mode':10s} {'S':>4s} {'B':>3s} {'fwd ms':>15s} {'fwd+bwd ms':>15s} {'pairs/render':>13s}")
    for mode in args.modes:
        for size in args.sizes:
            for batch in args.batches:
                verts, faces = bench_mesh(batch, dtype)
                tex = None
                if mode == "textured":
                    tex = torch.rand(batch, faces.shape[0], args.texels ** 2, 3, dtype=dtype)
                reps = args.reps if batch > 1 else 3 * args.reps
                tf, cf, pairs = time_render(verts, faces, size, args.sigma, tex, False, reps, cull=args.cull_backfaces)
                tb, cb, _ = time_render(verts, faces, size, args.sigma, tex, True, reps, cull=args.cull_backfaces)
                fwd = f"{1e3 * tf / batch:.2f} ({1e3 * cf / batch:.2f})"
                both = f"{1e3 * tb / batch:.2f} ({1e3 * cb / batch:.2f})"
                print(f"{mode:10s} {size:4d} {batch:3d} {fwd:>15s} {both:>15s} {pairs / batch:13.0f}", flush=True)


if __name__ == "__main__":
    main()
