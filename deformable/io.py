"""Mesh files in and out.

* :func:`load_mesh` reads anything trimesh reads (.obj/.ply/.off/.stl/.glb, a Scene is concatenated) and merges
  vertices that share a position (UV and normal seams split them in the file). :func:`load_mesh_with_sphere`
  also recovers the spherical UV map from the texture coordinates of a file :func:`save_obj` wrote, so a
  template's UV map survives a round trip through a file.
* :func:`save_obj` writes an OBJ, and with a UV image also the .mtl and .png beside it. The per-corner UVs come from
  the spherical map of :mod:`deformable.uv`; a face straddling the u seam gets its own unwrapped texture
  coordinates, so the texture is continuous across the seam in any viewer that repeats textures (the OBJ
  default; trimesh wraps too).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import atomic
from .uv import sphere_to_uv, uv_to_sphere

__all__ = ["MeshFileError", "load_mesh", "load_mesh_with_sphere", "merge_by_position", "save_obj", "obj_corner_uvs"]


class MeshFileError(ValueError):
    """A mesh file that cannot be read or holds no usable triangle mesh; the message names the file."""


def _as_trimesh(obj, path):
    import trimesh

    if isinstance(obj, trimesh.Scene):
        meshes = [g for g in obj.dump() if isinstance(g, trimesh.Trimesh)] if len(obj.geometry) else []
        if not meshes:
            raise MeshFileError(f"{path}: the scene holds no triangle meshes")
        return trimesh.util.concatenate(meshes)
    if isinstance(obj, trimesh.Trimesh):
        return obj
    raise MeshFileError(f"{path}: not a triangle mesh (trimesh read a {type(obj).__name__})")


# Formats trimesh reads as text, and signatures of files users mistake for meshes. trimesh guesses the text
# encoding of a binary file with an optional package and fails with "No module named 'charset_normalizer'",
# which says nothing about the file, so such files are recognised first.
_TEXT_FORMATS = (".obj", ".off")
_SIGNATURES = ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"GIF8", "a GIF image"),
               (b"BM", "a BMP image"), (b"PK\x03\x04", "a zip archive"), (b"%PDF", "a PDF document"),
               (b"RIFF", "a RIFF (WebP / WAV) file"), (b"II*\x00", "a TIFF image"), (b"MM\x00*", "a TIFF image"))


def _not_a_text_mesh(path: Path) -> str | None:
    """Why a file with a text-format suffix cannot be that format, or None."""
    if path.suffix.lower() not in _TEXT_FORMATS:
        return None
    with open(path, "rb") as f:
        head = f.read(4096)
    fmt = path.suffix.lower()[1:].upper()
    a_fmt = ("an " if fmt[:1] in "AEIOU" else "a ") + fmt   # an OBJ, an OFF, a PLY
    for sig, what in _SIGNATURES:
        if head.startswith(sig):
            return f"is {what}, not {a_fmt} mesh"
    if b"\x00" in head:
        return f"is a binary file, not {a_fmt} mesh (which is text)"
    return None


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh and merge duplicated vertices by position.

    Degenerate faces (a repeated vertex index after merging) and unreferenced vertices are dropped.

    Args:
        path: any format trimesh reads.
    Returns:
        verts (V, 3) float64 and faces (F, 3) int64.
    Raises:
        MeshFileError naming the file when it is missing, unreadable, empty, not a triangle mesh, or has
        non-finite coordinates.
    """
    verts, faces, _ = load_mesh_with_sphere(path)
    return verts, faces


def load_mesh_with_sphere(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`load_mesh`, plus the spherical UV map stored in the file's texture coordinates, if it holds one.

    The texture coordinates count as a spherical map (the kind :func:`save_obj` writes) when every vertex's
    copies along the UV seams agree on v and on u up to whole turns (u is free on the poles). Any other UV
    layout (e.g. a chart unwrap from a modelling tool) gives None. Whether the map is also a valid embedding
    is for the caller to check.

    Returns:
        verts (V, 3), faces (F, 3), sphere (V, 3) unit vectors or None.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"{path}: no such file")
    why = _not_a_text_mesh(path)
    if why is not None:
        raise MeshFileError(f"{path}: {why}")
    try:
        obj = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for bad files; all mean "unreadable"
        raise MeshFileError(f"{path}: cannot be read as a mesh ({type(exc).__name__}: {exc})") from exc
    single = isinstance(obj, trimesh.Trimesh)
    mesh = _as_trimesh(obj, path)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if verts.shape[0] == 0 or faces.shape[0] == 0:
        raise MeshFileError(f"{path}: empty mesh ({verts.shape[0]} vertices, {faces.shape[0]} faces)")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshFileError(f"{path}: faces are not triangles (shape {faces.shape})")
    if not np.all(np.isfinite(verts)):
        raise MeshFileError(f"{path}: {int((~np.isfinite(verts)).any(1).sum())} vertices have NaN/inf coordinates")
    if faces.min() < 0 or faces.max() >= verts.shape[0]:
        raise MeshFileError(f"{path}: faces index vertices outside [0, {verts.shape[0]})")
    uv = getattr(mesh.visual, "uv", None) if single else None
    merged, mfaces, remap = merge_by_position(verts, faces, return_index=True)
    if mfaces.shape[0] == 0:
        raise MeshFileError(f"{path}: every face is degenerate")
    sphere = None
    if uv is not None and len(uv) == verts.shape[0] and np.all(np.isfinite(uv)):
        sphere = _spherical_map_from_vt(np.asarray(uv, dtype=np.float64), remap, merged.shape[0])
    return merged, mfaces, sphere


def _spherical_map_from_vt(vt: np.ndarray, remap: np.ndarray, n: int, tol: float = 1e-7) -> np.ndarray | None:
    """Per-vertex sphere points from OBJ-convention texture coordinates of split vertices, or None if they are
    not one consistent spherical map (see :func:`load_mesh_with_sphere`)."""
    import torch

    keep = remap >= 0
    idx, vt = remap[keep], vt[keep]
    u, v = 2.0 * vt[:, 0] - 1.0, 1.0 - 2.0 * vt[:, 1]
    if np.any(np.abs(v) > 1.0 + tol):
        return None
    uniq, first = np.unique(idx, return_index=True)  # the first copy of each merged vertex
    if uniq.shape[0] != n:
        return None
    u0, v0 = u[first], v[first]
    du = np.remainder(u - u0[idx] + 1.0, 2.0) - 1.0
    polar = np.abs(v0[idx]) >= 1.0 - tol
    if np.any(np.abs(v - v0[idx]) > tol) or np.any((np.abs(du) > tol) & ~polar):
        return None
    uv = torch.from_numpy(np.stack((u0, np.clip(v0, -1.0, 1.0)), axis=1))
    return uv_to_sphere(uv).numpy()


def merge_by_position(
    verts: np.ndarray, faces: np.ndarray, rel_tol: float = 1e-9, return_index: bool = False
):
    """Merge vertices at the same position, drop degenerate faces and unreferenced vertices.

    Positions are compared after rounding to ``rel_tol`` times the bounding-box diagonal (file formats that
    store float32 or print few digits make seam copies equal only to that precision). Vertices keep the order
    and coordinates of their first occurrence, so an already-clean mesh comes back unchanged.

    Args:
        verts: (V, 3), faces: (F, 3).
        return_index: also return, for each input vertex, its index in the output (-1 if dropped).
    Returns:
        verts (V', 3) float64, faces (F', 3) int64 [, index (V,) int64].
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    q = max(float(np.linalg.norm(verts.max(0) - verts.min(0))), 1e-300) * rel_tol
    key = np.round(verts / q).astype(np.int64) if q > 0 else verts
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    # renumber unique positions by first occurrence
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0])
    remap = rank[inv]
    verts = verts[first[order]]
    faces = remap[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    faces = faces[keep]
    used = np.zeros(verts.shape[0], dtype=bool)
    used[faces.reshape(-1)] = True
    if not used.all():
        new = np.where(used, np.cumsum(used) - 1, -1)
        verts = verts[used]
        faces = new[faces]
        remap = new[remap]
    return (verts, faces, remap) if return_index else (verts, faces)


def obj_corner_uvs(sphere: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OBJ texture coordinates of every face corner from the spherical UV map.

    Each vertex gets one ``vt``. A face whose corners span more than half the u range crosses the seam; its
    corners with u < 0 get a second ``vt`` shifted by one full turn (u + 2), so the face is unwrapped. A corner on
    a pole (where u is undefined) takes the circular mean u of the face's other corners.

    Args:
        sphere: (V, 3) the template's sphere points.
        faces: (F, 3).
    Returns:
        vt (T, 2) in OBJ convention (origin bottom-left, ``vt_u = (u + 1) / 2``, ``vt_v = (1 - v) / 2``, possibly
        beyond 1 in u), and face_vt (F, 3) int64 indices into vt.
    """
    import torch

    faces = np.asarray(faces, dtype=np.int64)
    uv = sphere_to_uv(torch.as_tensor(np.asarray(sphere, dtype=np.float64))).numpy()  # (V, 2) in [-1, 1)
    cu = uv[faces, 0].copy()  # (F, 3)
    cv = uv[faces, 1].copy()
    s = np.asarray(sphere, dtype=np.float64)
    pole = (np.hypot(s[:, 0], s[:, 1]) < 1e-9 * np.linalg.norm(s, axis=1))[faces]
    if pole.any():
        ang = np.pi * cu
        c = np.where(pole, 0.0, np.cos(ang)).sum(1, keepdims=True)
        sn = np.where(pole, 0.0, np.sin(ang)).sum(1, keepdims=True)
        mean_u = np.arctan2(sn, c) / np.pi
        cu = np.where(pole, np.broadcast_to(mean_u, cu.shape), cu)
    seam = (cu.max(1) - cu.min(1)) > 1.0
    cu = np.where(seam[:, None] & (cu < 0), cu + 2.0, cu)
    corner_uv = np.stack((cu, cv), axis=-1).reshape(-1, 2)
    vt, inv = np.unique(np.round(corner_uv, 12), axis=0, return_inverse=True)
    vt_obj = np.stack(((vt[:, 0] + 1.0) / 2.0, (1.0 - vt[:, 1]) / 2.0), axis=1)
    return vt_obj, inv.reshape(-1, 3).astype(np.int64)


def save_obj(
    path: str | os.PathLike,
    verts: np.ndarray,
    faces: np.ndarray,
    texture: np.ndarray | None = None,
    sphere: np.ndarray | None = None,
) -> None:
    """Write a Wavefront OBJ, optionally textured with a spherical UV image.

    Coordinates are written with 17 significant digits, so float64 geometry round-trips exactly.

    Args:
        path: the .obj file; with a texture, ``<stem>.mtl`` and ``<stem>.png`` are written beside it (each file
            atomically, the .obj last, so a kill never leaves a torn file).
        verts: (V, 3).
        faces: (F, 3) int.
        texture: (H_uv, W_uv, 3) float in [0, 1], the UV image (row 0 = the +Z pole, see :mod:`deformable.uv`).
        sphere: (V, 3) sphere points of the UV map; default the normalised vertex directions (docs/conventions.md#uv-map).
    """
    path = Path(path)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"save_obj({path}): verts must be (V, 3) and faces (F, 3), got {verts.shape}, {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= verts.shape[0]):
        raise ValueError(f"save_obj({path}): faces index vertices outside [0, {verts.shape[0]})")
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    if texture is not None:
        from PIL import Image

        tex = np.asarray(texture, dtype=np.float64)
        if tex.ndim != 3 or tex.shape[2] != 3:
            raise ValueError(f"save_obj({path}): texture must be (H, W, 3), got {tex.shape}")
        if sphere is None:
            sphere = verts / np.linalg.norm(verts, axis=1, keepdims=True).clip(1e-12)
        vt, fvt = obj_corner_uvs(sphere, faces)
        mtl, png = path.with_suffix(".mtl"), path.with_suffix(".png")
        image = Image.fromarray((np.clip(tex, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
        atomic.atomic_write(png, lambda f: image.save(f, format="PNG"))
        atomic.write_text(mtl, "newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
                               f"map_Kd {png.name}\n")
        lines.append(f"mtllib {mtl.name}")
    lines.extend("v %.17g %.17g %.17g" % tuple(p) for p in verts)
    if texture is not None:
        lines.extend("vt %.17g %.17g" % tuple(t) for t in vt)
        lines.append("usemtl material_0")
        f1, t1 = faces + 1, fvt + 1
        lines.extend(
            f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f1.tolist(), t1.tolist())
        )
    else:
        lines.extend("f %d %d %d" % tuple(f) for f in (faces + 1).tolist())
    atomic.write_text(path, "\n".join(lines) + "\n")
