"""The synthetic category's appearance: cluttered backgrounds, a shared low-rank palette and symmetric painting
functions of the surface point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fitter.synthetic.shape_space import bird_part_distances


# ----------------------------------------------------------------------------------------------------------------
# Cluttered backgrounds
# ----------------------------------------------------------------------------------------------------------------
def random_background(H: int, W: int, rng: np.random.Generator) -> np.ndarray:
    """A cluttered, non-white background: a smooth random colour field with random shapes and stripes.

    Returns:
        (H, W, 3) float32 RGB in [0, 1].
    """
    gh, gw = int(rng.integers(2, 6)), int(rng.integers(2, 6))
    grid = rng.uniform(0.05, 0.85, size=(gh, gw, 3)).astype(np.float32)
    img = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(int(rng.integers(5, 14))):
        layer = img.copy()
        colour = tuple(float(c) for c in rng.uniform(0.0, 0.9, size=3))
        kind = rng.integers(0, 4)
        cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
        size = int(rng.integers(8, max(9, min(H, W) // 2)))
        if kind == 0:
            cv2.circle(layer, (cx, cy), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (size, int(rng.integers(4, size + 5)))
            cv2.ellipse(layer, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 2:
            w, h = int(rng.integers(6, size + 7)), int(rng.integers(6, size + 7))
            cv2.rectangle(layer, (cx - w, cy - h), (cx + w, cy + h), colour, -1)
        else:  # a band of parallel stripes across the image
            ang = rng.uniform(0, math.pi)
            d = np.array([math.cos(ang), math.sin(ang)])
            nrm = np.array([-d[1], d[0]])
            gap = float(rng.uniform(8, 30))
            thick = int(rng.integers(2, 7))
            L = H + W
            for k in range(-int(rng.integers(1, 5)), int(rng.integers(1, 5)) + 1):
                c = np.array([cx, cy]) + k * gap * nrm
                p0, p1 = (c - L * d).astype(int), (c + L * d).astype(int)
                cv2.line(layer, tuple(int(v) for v in p0), tuple(int(v) for v in p1), colour, thick, cv2.LINE_AA)
        a = float(rng.uniform(0.5, 1.0))
        img = a * layer + (1 - a) * img
    img = img + rng.normal(0.0, 0.015, size=img.shape).astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Textures: a shared low-rank palette and symmetric painting functions of the surface point
# ----------------------------------------------------------------------------------------------------------------
REGIONS = ("back", "belly", "breast", "wing", "wingbar", "cap", "throat", "beak", "tail", "tailtip", "eyering")
_BASE_PALETTE = np.array(
    [
        [0.35, 0.27, 0.20],  # back: brown
        [0.88, 0.85, 0.78],  # belly: off-white
        [0.80, 0.55, 0.30],  # breast: rufous
        [0.22, 0.20, 0.22],  # wing: dark
        [0.92, 0.92, 0.88],  # wingbar: white
        [0.15, 0.25, 0.55],  # cap: blue
        [0.95, 0.85, 0.35],  # throat: yellow
        [0.95, 0.60, 0.10],  # beak: orange
        [0.18, 0.15, 0.14],  # tail: near black
        [0.85, 0.85, 0.85],  # tailtip: light
        [0.97, 0.97, 0.97],  # eyering: white
    ]
)


@dataclass(frozen=True)
class Palette:
    """Per-instance region colours ``clip(mean + z @ directions + noise)``, ``z ~ N(0, I_rank)``.

    A low-rank colour space shared by the category, so instances vary like a species' plumage, not at random.
    """

    mean: np.ndarray  # (R, 3)
    directions: np.ndarray  # (rank, R, 3)
    noise: float = 0.03

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Returns (R, 3) colours in [0.02, 0.98] and the (rank,) latent code."""
        z = rng.standard_normal(self.directions.shape[0])
        c = self.mean + np.einsum("k,krc->rc", z, self.directions) + self.noise * rng.standard_normal(self.mean.shape)
        return np.clip(c, 0.02, 0.98), z


def build_palette(rng: np.random.Generator, rank: int = 3, spread: float = 0.09) -> Palette:
    """A category palette: the base colours jittered once, plus ``rank`` shared variation directions."""
    mean = np.clip(_BASE_PALETTE + 0.05 * rng.standard_normal(_BASE_PALETTE.shape), 0.05, 0.95)
    return Palette(mean, spread * rng.standard_normal((rank, len(REGIONS), 3)))


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend (N, 3) or (3,) colours a -> b by (N,) weights."""
    return a * (1 - t[:, None]) + b * t[:, None]


EYE_CENTRE = (0.197, -0.736, 0.228)  # on the head ellipsoid's surface, raw frame (+x; mirrored for the right eye)


def paint_bird(raw: np.ndarray, colours: np.ndarray, tau: float = 0.02) -> np.ndarray:
    """Colours of points on the procedural bird, symmetric in x (they depend on |x| only).

    Args:
        raw: (N, 3) surface points in the raw bird frame.
        colours: (R, 3) region colours in REGIONS order.
    Returns:
        (N, 3) RGB in [0, 1].
    """
    C = {name: colours[i] for i, name in enumerate(REGIONS)}
    x, y, z = np.abs(raw[:, 0]), raw[:, 1], raw[:, 2]
    ax = np.stack((x, y, z), axis=1)
    d = bird_part_distances(ax)
    w = np.exp(-(d - d.min(1, keepdims=True)) / tau)
    w = w / w.sum(1, keepdims=True)
    n = len(raw)
    one = np.ones(n)
    # body: dark back over a light belly, a rufous breast in front, dark wings with white wing bars on the sides
    body = _mix(C["belly"] * one[:, None], C["back"], _smoothstep(-0.12, 0.12, z - 0.02 + 0.08 * (y > 0.3)))
    body = _mix(body, C["breast"], _smoothstep(0.05, -0.15, y) * _smoothstep(0.10, -0.05, z))
    # the folded wing: an ellipse on the flank (|x| large), with slanted white bars near its front
    r_wing = ((y - 0.22) / 0.42) ** 2 + ((z - 0.06) / 0.21) ** 2
    wing = _smoothstep(0.22, 0.28, x) * _smoothstep(1.0, 0.8, r_wing)
    s_bar = y + 0.45 * z
    bars = (np.sin(2 * np.pi * s_bar / 0.15) > 0.5).astype(np.float64) * _smoothstep(-0.12, -0.05, s_bar) \
        * _smoothstep(0.40, 0.33, s_bar)
    body = _mix(body, _mix(C["wing"] * one[:, None], C["wingbar"], bars), wing)
    # head: coloured cap over a yellow throat, a black eye in a white ring
    head = _mix(C["throat"] * one[:, None], C["cap"], _smoothstep(0.08, 0.16, z + 0.25 * (y + 0.60)))
    e = np.linalg.norm(ax - np.asarray(EYE_CENTRE), axis=1)
    head = _mix(head, C["eyering"], (e < 0.072).astype(np.float64))
    head = _mix(head, np.array([0.03, 0.03, 0.03]), (e < 0.045).astype(np.float64))
    beak = C["beak"] * one[:, None]
    tail = _mix(C["tail"] * one[:, None], C["tailtip"], _smoothstep(1.10, 1.16, y))
    parts = np.stack((body, head, beak, tail), axis=1)  # BIRD_PARTS order
    return np.clip(np.einsum("np,npc->nc", w, parts), 0.0, 1.0)


def paint_generic(X: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Colours of points on any template in the CUB-like frame (head at -Y, up +Z), symmetric in x.

    Uses the normalised position only: dark back over light belly, a coloured front (\"head\") cap, a dark rear
    (\"tail\") with a light tip, striped side patches.

    Args:
        X: (N, 3) surface points in the template frame.
        colours: (R, 3) region colours in REGIONS order.
    Returns:
        (N, 3) RGB in [0, 1].
    """
    C = {name: colours[i] for i, name in enumerate(REGIONS)}
    lo, hi = X.min(0), X.max(0)
    ext = np.maximum(hi - lo, 1e-9)
    u = (X - lo) / ext  # in [0, 1]^3
    ax = np.abs(X[:, 0]) / max(np.abs(X[:, 0]).max(), 1e-9)
    one = np.ones(len(X))
    c = _mix(C["belly"] * one[:, None], C["back"], _smoothstep(0.40, 0.60, u[:, 2]))
    front = _mix(C["throat"] * one[:, None], C["cap"], _smoothstep(0.45, 0.6, u[:, 2]))
    c = _mix(c, front, _smoothstep(0.25, 0.18, u[:, 1]))
    rear = _mix(C["tail"] * one[:, None], C["tailtip"], _smoothstep(0.93, 0.97, u[:, 1]))
    c = _mix(c, rear, _smoothstep(0.78, 0.85, u[:, 1]))
    bars = (np.sin(2 * np.pi * u[:, 1] / 0.08) > 0.5).astype(np.float64)
    side = _smoothstep(0.6, 0.75, ax) * _smoothstep(0.3, 0.4, u[:, 1]) * _smoothstep(0.7, 0.6, u[:, 1])
    c = _mix(c, _mix(C["wing"] * one[:, None], C["wingbar"], bars), side)
    return np.clip(c, 0.0, 1.0)


def surface_points_of_directions(
    dirs: np.ndarray, sphere: np.ndarray, faces: np.ndarray, verts: np.ndarray, k: int = 8,
) -> np.ndarray:
    """Template surface points under sphere directions (the inverse of the spherical UV map, face by face).

    A direction ``d`` lies in the spherical face whose chord triangle its ray crosses; the barycentrics of that
    crossing, applied to the template's vertices, give the surface point. Candidate faces are the ``k`` whose
    centroid directions are nearest to ``d``.

    Args:
        dirs: (N, 3) directions (any length).
        sphere: (V, 3) unit sphere points of the template's vertices; faces: (F, 3); verts: (V, 3) template.
    Returns:
        (N, 3) surface points.
    """
    from scipy.spatial import cKDTree

    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    S = sphere[faces]  # (F, 3 corners, 3)
    cen = S.mean(1)
    cen = cen / np.linalg.norm(cen, axis=1, keepdims=True)
    Minv = np.linalg.inv(np.transpose(S, (0, 2, 1)))  # solves [S0 S1 S2] w = d for the ray-plane crossing
    _, cand = cKDTree(cen).query(d, k=min(k, len(faces)))
    w = np.einsum("nkij,nj->nki", Minv[cand], d)  # (N, k, 3), proportional to the barycentrics
    w = w / w.sum(-1, keepdims=True)
    best = w.min(-1).argmax(1)  # the face the direction is most inside
    f = cand[np.arange(len(d)), best]
    b = np.clip(w[np.arange(len(d)), best], 0.0, None)
    b = b / b.sum(-1, keepdims=True)
    return np.einsum("ni,nic->nc", b, verts[faces[f]])
