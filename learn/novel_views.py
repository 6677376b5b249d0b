"""Novel views of the fitted instances: extra training samples for g with exact cameras.

A fit RUN holds, for every instance, a textured mesh in the template's frame. Rendering instance ``i`` under a
camera it was never seen from gives a sample whose camera target is exact by construction, which a collection of
a hundred photos cannot provide: g sees each photo from one viewpoint only, and from photos alone it stays far
from the targets even of its own training crops.

The view camera of a sample is the fitted rotation of another instance ``j`` of the collection, turned about the
object's up axis and tilted about the camera's x axis,

    R = R_x(tilt) R_j R_z(turn),      turn ~ U(-turn_deg, turn_deg),  tilt ~ U(-tilt_deg, tilt_deg),

so the views follow the collection's own viewpoint distribution (as the fit estimated it) and fill in around it.
Scale and translation frame the projected mesh the way :func:`fitter.inputs.preprocess.square_crop` frames a mask
(square window of side ``max(w, h) (1 + 2 padding)`` around its box), then move by the crop augmentation's
scale and jitter, so a view looks like a crop of a photo. Views are rendered on white (as a masked input is
shown to the networks) at twice the sample resolution and area-averaged, which anti-aliases the edge.

Photo textures
    The fitted textures are low-rank (a few basis modes on a small UV image): a view painted with them is a
    blurred bird, while the photos g is tested on carry sharp markings. :func:`photo_face_textures` paints
    each instance with its own photo instead, projected through its fitted camera onto the texels it sees; a
    texel the photo does not see takes the colour of its mirror texel where that one is seen (the category is
    bilaterally symmetric), and the fitted texture elsewhere.

Model samples
    The views above show the hundred fitted shapes only, and g and f then meet new shapes first at test time.
    :func:`sample_model_shapes` draws new instances of the learned morphable model: coefficients from the
    Gaussian of the fitted ones (their mean and covariance), the per-instance residual of a random fitted
    instance, painted with that instance's texture. Their views are rendered as above, and f's shape targets
    for them are the drawn coefficients.

Texture swaps
    The collection shows each fitted shape with one texture only. A share of the views (``texture_swap``)
    paints an instance's shape with another instance's texture (the texels of every instance share the
    template's layout), so g and f see shape and texture pairs beyond the hundred of the collection; f's
    texture target for such a view is the donor's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from deformable.cameras import NDCCameras, quat_from_axis_angle, quat_mul
from deformable.rasterizer import soft_rasterize
from deformable.texels import texel_barycentrics
from deformable.uv import sample_face_textures
from fitter.inputs.preprocess import frame_camera
from fitter.model import InstanceState

from .data import Augmentation, SampleBatch, mirror_cameras, reframe_ndc, sample_framing
from .decoder import MeshDecoder

__all__ = ["NovelViews", "NovelViewSettings", "instance_photo_textures", "mirror_texel_map", "photo_face_textures",
           "render_novel_views", "sample_model_shapes", "join_views"]


def mirror_texel_map(verts: torch.Tensor, faces: torch.Tensor, T: int) -> torch.Tensor:
    """For every texel of a bilaterally symmetric mesh (mirror plane x = 0), the index of its mirror texel.

    Args:
        verts: (V, 3) a symmetric shape (the template); faces: (F, 3) long; T: texels per face edge.
    Returns:
        (F * T * T,) long: texel ``i`` (flattened ``face * T * T + texel``) mirrors onto texel ``map[i]``.
    """
    from scipy.spatial import cKDTree

    bary = texel_barycentrics(T, dtype=torch.float64)
    pts = torch.einsum("tk,fkc->ftc", bary, verts.double().cpu()[faces.cpu()]).reshape(-1, 3).numpy()
    mirrored = pts * (-1.0, 1.0, 1.0)
    _, idx = cKDTree(pts).query(mirrored)
    return torch.as_tensor(idx, dtype=torch.long)


@torch.no_grad()
def photo_face_textures(verts: torch.Tensor, faces: torch.Tensor, T: int, cameras: NDCCameras, photos: torch.Tensor,
                        masks: torch.Tensor, fallback: torch.Tensor, mirror: torch.Tensor,
                        depth_tol: float = 0.03) -> torch.Tensor:
    """Face textures sampled from each instance's photo through its camera (module docstring, photo textures).

    A texel is seen with weight ``w = facing * mask * visible``: ``facing`` ramps from 0 for faces at grazing
    angles (whose projections smear a pixel over the face) to 1 beyond about 50 degrees from grazing, ``mask``
    is the photo's mask at the texel's projection, and ``visible`` is 1 when the texel is no farther than
    ``depth_tol`` (a fraction of the instance's depth extent) behind the front surface there, read from a
    near-hard depth render at the photo's resolution. The colour is then

        w photo + (1 - w) (w' photo' + (1 - w') fallback),    ' = the mirror texel.

    Args:
        verts: (B, V, 3) fitted shapes; faces: (F, 3) long; T: texels per face edge.
        cameras: (B,) NDC cameras of the photos' crops.
        photos: (B, 3, S, S) crops in [0, 1]; masks: (B, S, S) in [0, 1].
        fallback: (B, F, T*T, 3) colours where neither a texel nor its mirror is seen (the fitted texture).
        mirror: (F*T*T,) long from :func:`mirror_texel_map`.
    Returns:
        (B, F, T*T, 3) face textures in [0, 1].
    """
    B, n_faces = verts.shape[0], faces.shape[0]
    TT, S = T * T, photos.shape[-1]
    bary = texel_barycentrics(T, dtype=verts.dtype).to(verts.device)
    tri = verts[:, faces]                                                  # (B, F, 3, 3)
    p = cameras.project(torch.einsum("tk,bfkc->bftc", bary, tri).reshape(B, n_faces * TT, 3))  # (B, F*TT, 3)
    normal = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    normal = torch.einsum("bij,bfj->bfi", cameras.rotations().to(verts.dtype), normal)
    # the camera looks along +z, so an outward normal facing it has a negative z
    facing = (-normal[..., 2] / normal.norm(dim=-1).clamp_min(1e-12)).repeat_interleave(TT, dim=1)
    w_facing = (facing / 0.3).clamp(0.0, 1.0)
    # depth in [0, 1] over each instance, rendered with a second channel of ones that gives the faces' total
    # weight at a pixel (the rest is the background's)
    z = p[..., 2]
    zlo, zhi = z.amin(dim=1, keepdim=True), z.amax(dim=1, keepdim=True)
    z01 = (z - zlo) / (zhi - zlo).clamp_min(1e-12)
    tex = torch.stack((z01, torch.ones_like(z01)), dim=-1).reshape(B, n_faces, TT, 2)
    pv = cameras.project(verts)
    depth = soft_rasterize(pv, faces, S, sigma=1e-3 * (2.0 / S) ** 2, gamma=1e-4, face_textures=tex).rgb
    depth = (depth[..., 0] / depth[..., 1].clamp_min(1e-6))[:, None]      # (B, 1, S, S)
    grid = p[:, None, :, :2].to(photos.dtype)                              # (B, 1, F*TT, 2), NDC = align_corners False
    front = F.grid_sample(depth.to(photos.dtype), grid, mode="bilinear", padding_mode="border",
                          align_corners=False)[:, 0, 0]
    visible = (z01 <= front.to(z01.dtype) + depth_tol).to(w_facing.dtype)
    colour = F.grid_sample(photos, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, :, 0]
    inside = F.grid_sample(masks[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0, 0]
    w = (w_facing * inside.to(w_facing.dtype) * visible)[..., None]        # (B, F*TT, 1)
    c = colour.permute(0, 2, 1).to(fallback.dtype)                          # (B, F*TT, 3)
    fb = fallback.reshape(B, n_faces * TT, 3)
    wm, cm = w[:, mirror], c[:, mirror]
    out = w * c + (1.0 - w) * (wm * cm + (1.0 - wm) * fb)
    return out.reshape(B, n_faces, TT, 3).clamp(0.0, 1.0)


@torch.no_grad()
def instance_photo_textures(decoder: MeshDecoder, instances: InstanceState, cameras: NDCCameras, photos: torch.Tensor,
                            masks: torch.Tensor, batch: int = 16) -> torch.Tensor:
    """:func:`photo_face_textures` of fitted instances, their fitted textures as the fallback.

    Args:
        decoder: the RUN's :class:`MeshDecoder`.
        instances: the N fitted instances (their codes; the UV residual is not used).
        cameras: (N,) their fitted cameras in the NDC of the photo crops.
        photos: (N, 3, S, S) uint8 or float in [0, 1]; masks: (N, S, S) likewise.
    Returns:
        (N, F, T*T, 3) float32 face textures, on the CPU.
    """
    dev, T = decoder.device, decoder.texels
    mirror = mirror_texel_map(torch.as_tensor(decoder.template.verts), decoder.faces, T).to(dev)
    scale = 255.0 if photos.dtype == torch.uint8 else 1.0
    out = []
    n = instances.coef.shape[0]
    for start in range(0, n, batch):
        r = torch.arange(start, min(start + batch, n))
        V = decoder.full_verts(instances.coef[r].to(dev), instances.residual[r].to(dev))
        fallback = sample_face_textures(decoder.textures(instances.tex_code[r].to(dev)), decoder.texel_uv)
        out.append(photo_face_textures(V, decoder.faces, T, cameras[r].to(dev), photos[r].to(dev).float() / scale,
                                       masks[r].to(dev).float() / scale, fallback, mirror).float().cpu())
    return torch.cat(out)


def sample_model_shapes(coef: torch.Tensor, n: int, generator: torch.Generator | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """New instances of a morphable model: coefficients from the Gaussian of fitted ones (module docstring).

    Each draw is ``mean + z (coef - mean) / sqrt(N - 1)`` with ``z ~ N(0, I_N)`` a row: the draws have exactly the
    fitted coefficients' mean and covariance without factorising it (and stay in their span).

    Args:
        coef: (N, M) fitted coefficients, N >= 2.
        n: instances to draw.
    Returns:
        coef (n, M) drawn coefficients; donors (n,) long, the fitted instance each one takes its residual and
        texture from.
    """
    N = coef.shape[0]
    if N < 2:
        raise ValueError(f"sampling the morphable model needs at least 2 fitted instances, got {N}")
    c = coef.detach().cpu().to(torch.float64)
    mean = c.mean(dim=0)
    z = torch.randn(n, N, generator=generator, dtype=torch.float64)
    drawn = mean + z @ (c - mean) / math.sqrt(N - 1)
    donors = torch.randint(0, N, (n,), generator=generator)
    return drawn.to(coef.dtype), donors


@dataclass
class NovelViews:
    """Rendered views held in memory as 8-bit, with their exact NDC cameras.

    Attributes:
        rows: (N,) long, the shape each view shows: an index into the RUN's instances, then (after them) into
            the model samples trained on beside them (:func:`join_views`).
        images: (N, 3, S, S) uint8 on white; masks: (N, S, S) uint8 alpha.
        cameras: (N,) float32 NDC cameras of the views.
        tex_rows: (N,) long, the instance whose texture paints each view (``rows`` unless swapped).
    """

    rows: torch.Tensor
    images: torch.Tensor
    masks: torch.Tensor
    cameras: NDCCameras
    tex_rows: torch.Tensor

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def sample(self, index: torch.Tensor, mirror: float, generator: torch.Generator | None = None,
               device=None) -> tuple[SampleBatch, NDCCameras]:
        """Views ``index``, each mirrored with probability ``mirror`` (image flipped, flip camera).

        Returns:
            A :class:`SampleBatch` (``rows`` are the instances shown; no windows) and its (B,) target cameras.
        """
        index = torch.as_tensor(index, dtype=torch.long).cpu()
        mirrored = torch.rand(len(index), generator=generator) < mirror
        img = self.images[index].float() / 255.0
        msk = self.masks[index].float() / 255.0
        img = torch.where(mirrored[:, None, None, None], img.flip(-1), img)
        msk = torch.where(mirrored[:, None, None], msk.flip(-1), msk)
        cameras = mirror_cameras(self.cameras[index], mirrored)
        batch = SampleBatch(rows=self.rows[index].to(device), images=img.to(device), masks=msk.to(device), windows=[],
                            mirrored=mirrored.to(device),
                            angles=torch.zeros(len(index), dtype=torch.float64, device=device),
                            tex_rows=self.tex_rows[index].to(device))
        return batch, cameras.to(device)


@dataclass(frozen=True)
class NovelViewSettings:
    """How :func:`render_novel_views` draws and frames its views.

    Attributes:
        per_instance: views of each shape.
        size: sample resolution S.
        padding: crop padding, as the photo crops.
        augmentation: its ``scale`` and ``jitter`` move the framing as they move a photo's crop window.
        turn_deg, tilt_deg: half-ranges of the turn about the object's up axis and the tilt about the camera's
            x axis, away from a fitted viewpoint.
        texture_swap: probability that a view shows its shape painted with the texture of another instance (drawn
            uniformly): new shape and texture pairs, where the collection holds each shape with one texture only.
        batch: views rendered at once.
    """

    per_instance: int
    size: int
    padding: float
    augmentation: Augmentation
    turn_deg: float = 30.0
    tilt_deg: float = 40.0
    texture_swap: float = 0.0
    batch: int = 32


@torch.no_grad()
def render_novel_views(decoder: MeshDecoder, coef: torch.Tensor, residual: torch.Tensor, tex_code: torch.Tensor,
                       q_fitted: torch.Tensor, settings: NovelViewSettings, generator: torch.Generator | None = None,
                       face_textures: torch.Tensor | None = None, texture_rows: torch.Tensor | None = None,
                       progress: bool = False) -> NovelViews:
    """Render ``settings.per_instance`` views of every shape (module docstring).

    Args:
        decoder: the RUN's :class:`MeshDecoder`.
        coef: (N, M), residual: (N, P+L, 3): the shapes to show (fitted instances or model samples).
        tex_code: (Nt, Mt): the fitted instances' texture codes.
        q_fitted: (Nq, 4) the fitted rotations (the viewpoints the views are drawn around).
        settings: the views' number, framing and augmentation.
        face_textures: (Nt, F, T*T, 3) colours to paint the instances with (:func:`photo_face_textures`);
            default their fitted UV textures.
        texture_rows: (N,) long, the texture each shape is painted with (default ``arange(N)``: the shapes are
            the fitted instances; model samples name their donors).
    Returns:
        :class:`NovelViews` of ``N * per_instance`` views, on the CPU.
    """
    from tqdm.auto import tqdm

    per_instance, size, padding = settings.per_instance, settings.size, settings.padding
    N = coef.shape[0]
    n = N * per_instance
    dev = decoder.device
    rows = torch.arange(N).repeat_interleave(per_instance)
    others = torch.randint(0, q_fitted.shape[0], (n,), generator=generator)
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    turn = quat_from_axis_angle((0.0, 0.0, 1.0), torch.deg2rad(u[:, 0] * settings.turn_deg))
    tilt = quat_from_axis_angle((1.0, 0.0, 0.0), torch.deg2rad(u[:, 1] * settings.tilt_deg))
    q_all = quat_mul(tilt, quat_mul(q_fitted.detach().cpu().to(torch.float64)[others], turn)).to(torch.float32)
    zoom, shift = (x.to(torch.float32) for x in sample_framing(n, settings.augmentation, generator))
    swap = torch.rand(n, generator=generator) < settings.texture_swap
    own = rows if texture_rows is None else torch.as_tensor(texture_rows, dtype=torch.long).cpu()[rows]
    tex_rows = torch.where(swap, torch.randint(0, tex_code.shape[0], (n,), generator=generator), own)
    images, masks, cams = [], [], []
    S2 = 2 * size
    # an edge about a quarter of a (supersampled) pixel wide, with the back faces (no seams)
    render = decoder.settings(S2, sigma=0.25 * (2.0 / S2) ** 2, cull_backfaces=False)
    for start in tqdm(range(0, n, settings.batch), desc="novel views", unit="batch", disable=not progress):
        idx = torch.arange(start, min(start + settings.batch, n))
        r = rows[idx]
        V = decoder.full_verts(coef[r].to(dev), residual[r].to(dev))
        tr = tex_rows[idx]
        if face_textures is None:
            ft = sample_face_textures(decoder.textures(tex_code[tr].to(dev)), decoder.texel_uv)
        else:
            ft = face_textures[tr].to(dev)
        q = q_all[idx].to(dev)
        s, t = frame_camera(V, q, padding)
        s, t = reframe_ndc(s, t, zoom[idx].to(dev), shift[idx].to(dev))
        cam = NDCCameras(s, t, q)
        alpha, rgb = decoder.render(V, None, cam, render, face_textures=ft)
        img = rgb * alpha[..., None] + (1.0 - alpha[..., None])
        img = F.avg_pool2d(img.permute(0, 3, 1, 2), 2)
        alpha = F.avg_pool2d(alpha[:, None], 2)[:, 0]
        images.append((img.clamp(0, 1) * 255).round().to(torch.uint8).cpu())
        masks.append((alpha.clamp(0, 1) * 255).round().to(torch.uint8).cpu())
        cams.append(cam.to("cpu"))
    return NovelViews(rows=rows, images=torch.cat(images), masks=torch.cat(masks), cameras=NDCCameras.cat(cams),
                      tex_rows=tex_rows)


def join_views(views: list[NovelViews], row_offsets: list[int]) -> NovelViews:
    """One :class:`NovelViews` of several, the ``rows`` of ``views[k]`` moved by ``row_offsets[k]`` (so that views
    of fitted instances and of model samples index one table of shapes)."""
    cat = lambda name: torch.cat([getattr(v, name) for v in views])  # noqa: E731
    return NovelViews(rows=torch.cat([v.rows + o for v, o in zip(views, row_offsets)]), images=cat("images"),
                      masks=cat("masks"), cameras=NDCCameras.cat([v.cameras for v in views]),
                      tex_rows=cat("tex_rows"))
