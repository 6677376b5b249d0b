"""Novel views of the fitted instances: extra training samples for g with exact cameras.

A fit RUN holds, for every instance, a textured mesh in the template's frame. Rendering instance ``i`` under a
camera it was never seen from gives a sample whose camera target is exact by construction, which a collection of
a hundred photos cannot provide: g sees each photo from one viewpoint only, and on the demo it stays at about
20 degrees on its own training crops.

The view camera of a sample is the fitted rotation of another instance ``j`` of the collection, turned about the
object's up axis and tilted about the camera's x axis,

    R = R_x(tilt) R_j R_z(turn),      turn ~ U(-turn_deg, turn_deg),  tilt ~ U(-tilt_deg, tilt_deg),

so the views follow the collection's own viewpoint distribution (as the fit estimated it) and fill in around it.
Scale and translation frame the projected mesh the way :func:`fitter.preprocess.square_crop` frames a mask
(square window of side ``max(w, h) (1 + 2 padding)`` around its box), then move by the crop augmentation's
scale and jitter, so a view looks like a crop of a photo. Views are rendered on white (as a masked input is
shown to the networks) at twice the sample resolution and area-averaged, which anti-aliases the edge.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from deformable.cameras import quat_from_axis_angle, quat_mul, quat_to_matrix

from .data import Augmentation, SampleBatch, mirror_cameras, sample_framing
from .decoder import MeshDecoder

__all__ = ["NovelViews", "frame_camera", "render_novel_views"]


def frame_camera(verts: torch.Tensor, q: torch.Tensor, padding: float) -> tuple[torch.Tensor, torch.Tensor]:
    """NDC scale and translation that frame projected meshes as :func:`fitter.preprocess.square_crop` frames masks.

    Args:
        verts: (B, V, 3) object-frame shapes; q: (B, 4) rotations.
        padding: the crop padding (fraction of the box's longer side on each side).
    Returns:
        s (B,), t (B, 2): the box of ``(R X)_xy`` maps to the centred square of half-side ``1 / (1 + 2 padding)``.
    """
    R = quat_to_matrix(q).to(verts.dtype)
    xy = torch.einsum("bij,bvj->bvi", R, verts)[..., :2]
    lo, hi = xy.amin(dim=1), xy.amax(dim=1)
    side = (hi - lo).amax(dim=1) * (1.0 + 2.0 * padding)
    s = 2.0 / side
    return s, -s[:, None] * 0.5 * (lo + hi)


@dataclass
class NovelViews:
    """Rendered views held in memory as 8-bit, with their exact NDC cameras.

    Attributes:
        rows: (N,) long, the fitted instance each view shows (index into the RUN's instances).
        images: (N, 3, S, S) uint8 on white; masks: (N, S, S) uint8 alpha.
        s: (N,), t: (N, 2), q: (N, 4) float32 NDC cameras of the views.
    """

    rows: torch.Tensor
    images: torch.Tensor
    masks: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def sample(self, index: torch.Tensor, mirror: float, generator: torch.Generator | None = None,
               device=None) -> tuple[SampleBatch, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Views ``index``, each mirrored with probability ``mirror`` (image flipped, flip camera, SPEC 1.6).

        Returns:
            A :class:`SampleBatch` (``rows`` are the instances shown; no windows) and its target cameras
            s (B,), t (B, 2), q (B, 4).
        """
        index = torch.as_tensor(index, dtype=torch.long).cpu()
        mirrored = torch.rand(len(index), generator=generator) < mirror
        img = self.images[index].float() / 255.0
        msk = self.masks[index].float() / 255.0
        img = torch.where(mirrored[:, None, None, None], img.flip(-1), img)
        msk = torch.where(mirrored[:, None, None], msk.flip(-1), msk)
        s, t, q = mirror_cameras(self.s[index], self.t[index], self.q[index], mirrored)
        batch = SampleBatch(rows=self.rows[index].to(device), images=img.to(device), masks=msk.to(device), windows=[],
                            mirrored=mirrored.to(device),
                            angles=torch.zeros(len(index), dtype=torch.float64, device=device))
        return batch, (s.to(device), t.to(device), q.to(device))


@torch.no_grad()
def render_novel_views(decoder: MeshDecoder, coef: torch.Tensor, residual: torch.Tensor, tex_code: torch.Tensor,
                       q_fitted: torch.Tensor, per_instance: int, size: int, padding: float,
                       augmentation: Augmentation, turn_deg: float = 30.0, tilt_deg: float = 10.0,
                       generator: torch.Generator | None = None, batch: int = 32, progress: bool = False
                       ) -> NovelViews:
    """Render ``per_instance`` views of every fitted instance (module docstring).

    Args:
        decoder: the RUN's :class:`MeshDecoder`.
        coef: (N, M), residual: (N, P+L, 3), tex_code: (N, Mt): the fitted instances.
        q_fitted: (N, 4) their fitted rotations (the viewpoints the views are drawn around).
        per_instance: views of each instance.
        size: sample resolution S.
        padding: crop padding, as the photo crops.
        augmentation: its ``scale`` and ``jitter`` move the framing as they move a photo's crop window.
        turn_deg, tilt_deg: half-ranges of the turn about the object's up axis and the tilt about the camera's
            x axis.
    Returns:
        :class:`NovelViews` of ``N * per_instance`` views, on the CPU.
    """
    from tqdm.auto import tqdm

    N = coef.shape[0]
    n = N * per_instance
    dev = decoder.device
    rows = torch.arange(N).repeat_interleave(per_instance)
    others = torch.randint(0, N, (n,), generator=generator)
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    turn = quat_from_axis_angle((0.0, 0.0, 1.0), torch.deg2rad(u[:, 0] * turn_deg))
    tilt = quat_from_axis_angle((1.0, 0.0, 0.0), torch.deg2rad(u[:, 1] * tilt_deg))
    q_all = quat_mul(tilt, quat_mul(q_fitted.detach().cpu().to(torch.float64)[others], turn)).to(torch.float32)
    zoom, shift = (x.to(torch.float32) for x in sample_framing(n, augmentation, generator))
    images, masks, cams = [], [], []
    S2 = 2 * size
    sigma = 0.25 * (2.0 / S2) ** 2  # an edge about a quarter of a (supersampled) pixel wide
    for start in tqdm(range(0, n, batch), desc="novel views", unit="batch", disable=not progress):
        idx = torch.arange(start, min(start + batch, n))
        r = rows[idx]
        V = decoder.full_verts(coef[r].to(dev), residual[r].to(dev))
        uv = decoder.textures(tex_code[r].to(dev))
        q = q_all[idx].to(dev)
        s, t = frame_camera(V, q, padding)
        # a window a times the nominal side, centred (jx, jy) nominal sides away: x -> (x - 2 j) / a in NDC
        a, j = zoom[idx].to(dev), shift[idx].to(dev)
        s, t = s / a, (t - 2.0 * j) / a[:, None]
        alpha, rgb = decoder.render(V, uv, s, t, q, S2, sigma=sigma, cull_backfaces=False)
        img = rgb * alpha[..., None] + (1.0 - alpha[..., None])
        img = F.avg_pool2d(img.permute(0, 3, 1, 2), 2)
        alpha = F.avg_pool2d(alpha[:, None], 2)[:, 0]
        images.append((img.clamp(0, 1) * 255).round().to(torch.uint8).cpu())
        masks.append((alpha.clamp(0, 1) * 255).round().to(torch.uint8).cpu())
        cams.append((s.cpu(), t.cpu(), q.cpu()))
    return NovelViews(rows=rows, images=torch.cat(images), masks=torch.cat(masks),
                      s=torch.cat([c[0] for c in cams]), t=torch.cat([c[1] for c in cams]),
                      q=torch.cat([c[2] for c in cams]))
