"""Compiled CPU path of :func:`deformable.rasterizer.soft_rasterize` (same maths, same results).

The kernel is ``deformable/csrc/soft_raster.cpp``: plain C++ with a C ABI, built with the system compiler on
first use and loaded with :mod:`ctypes` (no torch headers, so a build takes seconds, not a minute). Builds are
cached in ``$CMFIT_CACHE`` (default ``~/.cache/cmfit``) under a name keyed by the source, the compiler, its flags
and the host CPU (``-march=native``), and written under a temporary name then renamed, so that processes
building at the same time never load a half-written library.

Work is split into screen tiles: faces are binned by their pixel boxes grown by the cull radius, and each
(batch element, tile) walks its faces' boxes inside the tile 8 (float) or 4 (double) pixels at a time, in raster
order over the box so that narrow boxes do not waste lanes, and compress-stores the kept pairs; the
transcendental parts then run over all of the tile's pairs in one long loop of full vectors, accumulating into
the tile's per-pixel buffers (in L1). Backward recomputes the pairs and reduces them onto per-face vertex
gradients (the exact gradient of the squared distance to the closest point of the closest edge, and of the
clipped barycentrics) and texel gradients. The whole forward is one OpenMP parallel region over
torch.get_num_threads() threads: on a loaded machine each fork or barrier is expensive.

It is several times faster than the pure-torch path; ``bench/render.py`` measures both
(``bench/results/render.md``, ``bench/results/defaults.md``).

``python -m deformable.rasterizer_compiled`` builds the library and prints which path soft_rasterize uses.
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = ["load", "available", "build_error", "soft_rasterize_compiled", "library_path", "supports"]

SOURCE = Path(__file__).resolve().parent / "csrc" / "soft_raster.cpp"
# -ffast-math is left out on purpose: the kernel relies on inf (culled depths, degenerate faces' cap) and on
# exact copysign / comparisons. -ffp-contract=fast allows FMAs (ISO C++ mode would forbid them).
FLAGS = ["-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=gnu++17", "-ffp-contract=fast"]
ABI_VERSION = 4
# Tile side in pixels (a multiple of 8): 16 x 16 accumulators of a few channels stay in L1.
TILE = 16

_LOCK = threading.Lock()
_LIB = None
_ERROR: str | None = None
_WARNED = False
_PATH: Path | None = None


class _Params(ctypes.Structure):
    # Mirrors struct SRParams in soft_raster.cpp.
    _fields_ = [("B", ctypes.c_int32), ("V", ctypes.c_int32), ("F", ctypes.c_int32), ("S", ctypes.c_int32),
                ("tile", ctypes.c_int32), ("cull_backfaces", ctypes.c_int32), ("T", ctypes.c_int32),
                ("C", ctypes.c_int32), ("n_tex", ctypes.c_int32), ("nthreads", ctypes.c_int32),
                ("k", ctypes.c_double), ("theta", ctypes.c_double), ("gamma", ctypes.c_double),
                ("radius", ctypes.c_double)]


def _cache_dir() -> Path:
    return Path(os.environ.get("CMFIT_CACHE") or Path.home() / ".cache" / "cmfit")


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "g++"))


def _host_cpu() -> str:
    """What -march=native depends on: the CPU model and its feature flags."""
    text = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags", "Features")):
                    text += line
                if line.strip() == "":
                    break  # the first processor is enough
    except OSError:
        pass
    return platform.machine() + "\n" + text


def _build_key(cxx: str) -> str:
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    h = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), cxx.encode(), version.encode(), _host_cpu().encode()):
        h.update(part)
        h.update(b"\0")
    return h.hexdigest()[:20]


def library_path() -> Path | None:
    """Where the built library for this source, compiler and CPU lives (None without a compiler)."""
    cxx = _compiler()
    return None if cxx is None else _cache_dir() / f"soft_raster-{_build_key(cxx)}.so"


def _build(path: Path, cxx: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp.so", dir=path.parent)
    os.close(fd)
    try:
        res = subprocess.run([cxx, *FLAGS, "-o", tmp, str(SOURCE)], capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            raise RuntimeError(f"{cxx} failed ({res.returncode}):\n{res.stderr[-4000:]}")
        os.replace(tmp, path)  # atomic: a concurrent loader sees the old name absent or the whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib) -> None:
    P, vp = ctypes.POINTER(_Params), ctypes.c_void_p
    lib.sr_abi_version.restype = ctypes.c_int
    for suf in ("f32", "f64"):
        f = getattr(lib, f"sr_forward_{suf}")
        f.argtypes = [P, vp, vp, vp, vp, vp, vp, vp, vp, ctypes.POINTER(ctypes.c_int64), ctypes.c_int]
        f.restype = vp
        f = getattr(lib, f"sr_backward_{suf}")
        f.argtypes, f.restype = [P, vp, vp, vp, vp, vp, vp, vp, vp, vp, vp, vp], None
        f = getattr(lib, f"sr_free_{suf}")
        f.argtypes, f.restype = [vp], None


def load(raise_errors: bool = False):
    """The loaded kernel library, building it first if needed.

    Args:
        raise_errors: raise a RuntimeError when it cannot be built or loaded, instead of returning None
            (after one warning per process).
    Returns:
        the ctypes library, or None.
    """
    global _LIB, _ERROR, _WARNED, _PATH
    with _LOCK:
        if _LIB is None and _ERROR is None:
            try:
                cxx = _compiler()
                if cxx is None:
                    raise RuntimeError(f"no C++ compiler found ({os.environ.get('CXX', 'g++')} is not on PATH)")
                path = library_path()
                if not path.exists():
                    _build(path, cxx)
                lib = ctypes.CDLL(str(path))
                _declare(lib)
                if lib.sr_abi_version() != ABI_VERSION:
                    raise RuntimeError(f"{path} has ABI {lib.sr_abi_version()}, expected {ABI_VERSION}")
                _LIB, _PATH = lib, path
            except Exception as exc:  # any failure means: use the pure-torch path
                _ERROR = f"{type(exc).__name__}: {exc}"
        if _LIB is None:
            if raise_errors:
                raise RuntimeError(f"the compiled rasterizer is unavailable: {_ERROR}")
            if not _WARNED:
                _WARNED = True
                warnings.warn(f"deformable.rasterizer: compiled CPU kernel unavailable, using the pure-torch path "
                              f"({_ERROR})", RuntimeWarning, stacklevel=3)
        return _LIB


def available() -> bool:
    """Whether the compiled kernel builds and loads here (builds it on first call; never raises)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return load() is not None


def build_error() -> str | None:
    """Why the last build or load failed, or None."""
    return _ERROR


def _ptr(t: torch.Tensor | None):
    return None if t is None else ctypes.c_void_p(t.data_ptr())


_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


class _Context:
    """The kernel's per-call state (face data and tile lists) kept from forward for backward; freed with it."""

    def __init__(self, lib, suf: str, handle):
        self.lib, self.suf, self.handle = lib, suf, handle

    def __del__(self):
        if self.handle:
            getattr(self.lib, f"sr_free_{self.suf}")(self.handle)
            self.handle = None


class _CompiledSoftRasterFunction(torch.autograd.Function):
    """verts (B, V, 3), face_textures (B or 1, F, T*T, C) or None -> alpha (B, S, S)[, rgb (B, S, S, C)].

    Besides the kernel's context, forward keeps per-pixel results for backward: log(1 - A), and when textured
    the nearest kept depth and the softmax denominator.
    """

    @staticmethod
    def forward(ctx, verts, face_textures, faces, call: dict):
        lib, p, suf = call["lib"], call["params"], _SUFFIX[verts.dtype]
        B, S = p.B, p.S
        textured = face_textures is not None
        alpha = verts.new_empty(B, S, S)
        logt = verts.new_empty(B, S, S)
        rgb = zmin = den = None
        if textured:
            rgb = verts.new_empty(B, S, S, p.C)
            zmin = verts.new_empty(B, S, S)
            den = verts.new_empty(B, S, S)
        pairs = ctypes.c_int64(0)
        keep = bool(ctx.needs_input_grad[0] or ctx.needs_input_grad[1])
        handle = getattr(lib, f"sr_forward_{suf}")(
            ctypes.byref(p), _ptr(verts), _ptr(faces), _ptr(face_textures), _ptr(alpha), _ptr(logt), _ptr(rgb),
            _ptr(zmin), _ptr(den), ctypes.byref(pairs), int(keep))
        call["pairs"] = int(pairs.value)
        # Intermediates (no autograd history) ride on ctx; the texture input and the rgb output are saved.
        ctx.kernel = _Context(lib, suf, handle) if keep else None
        ctx.call, ctx.faces, ctx.textured, ctx.pixel = call, faces, textured, (logt, zmin, den)
        if not textured:
            return alpha
        ctx.save_for_backward(face_textures, rgb)
        return alpha, rgb

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_alpha, g_rgb=None):
        p = ctx.call["params"]
        logt, zmin, den = ctx.pixel
        tex, rgb = ctx.saved_tensors if ctx.textured else (None, None)
        dtype = logt.dtype
        g_alpha = None if g_alpha is None else g_alpha.to(dtype).contiguous()
        g_rgb = None if g_rgb is None or not ctx.textured else g_rgb.to(dtype).contiguous()
        # Both are zeroed by the kernel (inside its parallel region).
        g_verts = logt.new_empty(p.B, p.V, 3)
        g_tex = torch.empty_like(tex) if (tex is not None and g_rgb is not None) else None
        if g_alpha is None and g_rgb is None:
            g_verts.zero_()
        else:
            k = ctx.kernel
            getattr(k.lib, f"sr_backward_{k.suf}")(
                ctypes.byref(p), k.handle, _ptr(ctx.faces), _ptr(tex), _ptr(g_alpha), _ptr(g_rgb), _ptr(logt),
                _ptr(zmin), _ptr(den), _ptr(rgb), _ptr(g_verts), _ptr(g_tex))
        if ctx.textured and g_tex is None and ctx.needs_input_grad[1]:
            g_tex = torch.zeros_like(tex)
        return g_verts, g_tex, None, None


def supports(verts: torch.Tensor) -> bool:
    """Whether the compiled path handles these vertices (CPU, float32 or float64)."""
    return verts.device.type == "cpu" and verts.dtype in _SUFFIX


def soft_rasterize_compiled(verts, faces, image_size, sigma, gamma, face_textures, eps, cull_backfaces, T,
                            lib=None, tile: int = TILE):
    """The compiled path of :func:`deformable.rasterizer.soft_rasterize`, after its input checks.

    Args:
        verts: (B, V, 3) CPU float32 / float64 NDC vertices.
        faces: (F, 3) long vertex indices (F > 0), checked to lie in [0, V).
        face_textures: (B or 1, F, T*T, C) of verts' dtype, or None.
        T: texels per face edge (0 without textures).
        lib: the loaded library (default: load(raise_errors=True)).
    Returns:
        RenderOutput, differentiable w.r.t. verts and face_textures.
    """
    from deformable.rasterizer import RenderOutput, cull_radius

    lib = lib or load(raise_errors=True)
    B, Vn = verts.shape[:2]
    textured = face_textures is not None
    verts_c = verts.contiguous()
    tex_c = face_textures.contiguous() if textured else None
    params = _Params(B=B, V=Vn, F=faces.shape[0], S=image_size, tile=tile, cull_backfaces=int(bool(cull_backfaces)),
                     T=T if textured else 0, C=face_textures.shape[-1] if textured else 0,
                     n_tex=face_textures.shape[0] if textured else 1, nthreads=max(1, torch.get_num_threads()),
                     k=1.0 / math.sqrt(sigma), theta=math.log(1.0 / eps - 1.0), gamma=gamma,
                     radius=cull_radius(sigma, eps))
    faces_c = faces.to(device="cpu", dtype=torch.int64).contiguous()
    call: dict = {"lib": lib, "params": params}
    out = _CompiledSoftRasterFunction.apply(verts_c, tex_c, faces_c, call)
    alpha, rgb = out if textured else (out, None)
    return RenderOutput(alpha=alpha, rgb=rgb, pairs=call["pairs"])


def _main() -> int:
    from deformable import rasterizer

    ok = available()
    print(f"compiled rasterizer: {'built' if ok else 'unavailable'}"
          + (f" ({_PATH})" if ok else f" ({build_error()})"))
    print(f"soft_rasterize on CPU uses: {rasterizer.backend(torch.device('cpu'))}")
    return 0  # a missing compiler is not an error: soft_rasterize falls back to pure torch


if __name__ == "__main__":
    sys.exit(_main())
