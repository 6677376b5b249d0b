"""The camera-multiplex: K weak-perspective hypotheses per instance, their softmin weights, pruning
(docs/conventions.md#softmin-weights, #pruning).

Cameras are NDC cameras of each instance's square crop (conventions in :mod:`deformable.cameras`).
Updates are on the rotation manifold: a step ``omega`` (axis-angle, camera axes) is left-multiplied,
``q <- exp(omega) (x) q``, as the reference's offsets are (docs/conventions.md#camera-offsets), but without
their +-30 degree bound so hypotheses can travel as far as the losses ask.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from deformable.cameras import NDCCameras, multiplex_grid, quat_from_azelcr, quat_mul, rotation_error_deg
from deformable.rasterizer import RenderSettings, soft_rasterize
from deformable.shading import Lighting, lambertian_shading, mirror_lights, texel_normals
from deformable.texels import texels_per_edge
from fitter.inputs.preprocess import PreparedBatch, image_moments, moment_frame_samples
from fitter.losses import mask_loss, pixel_l1_loss, ssim_loss

__all__ = [
    "Multiplex",
    "softmin_weights",
    "normalised_losses",
    "axis_angle_to_quat",
    "zero_offsets",
    "offset_cameras",
    "render_hypotheses",
    "moment_matched_scale_translation",
    "silhouette_matched_cameras",
    "roll_dice_gain",
    "TILTED_ROLL_GAIN",
    "TILTED_MAX_ROLL",
    "TILT_GRID",
]

# The template's views the tilt is measured on, whatever the fit's grid: a roll also makes up for a grid's azimuth
# and elevation steps, which on the 8x5 grid gave upright collections gains of up to 0.024, on this one 0.008.
TILT_GRID = (16, 9)
# A collection whose median roll_dice_gain on TILT_GRID exceeds this looks tilted in its images: upright
# collections (the category suite's, the demo, shoes10, ners_car, the SoftRas renders) measured at most 0.008,
# collections under CUB's SfM cameras at least 0.025 (the suite's bird; the horse 0.10, the car 0.032).
TILTED_ROLL_GAIN = 0.015
# The rolled starts' range for a collection found tilted (FitConfig.init_max_roll None): under CUB's cameras a
# bird's up axis leans 36 degrees from the image's at the median.
TILTED_MAX_ROLL = 60.0


@dataclass
class Multiplex:
    """Per-instance camera hypotheses.

    Attributes:
        s: (N, K) scales; t: (N, K, 2) translations; q: (N, K, 4) rotations (NDC cameras of the crop).
        mask_loss, pixel_loss: (N, K) the latest per-hypothesis losses (detached).
        weights: (N, K) softmin weights p_k.
        poor_rounds: (N, K) consecutive checks a hypothesis has been poor (for restarts).
        light: (N, K, 3) each hypothesis's light in its camera frame (:mod:`deformable.shading`; used with
            ``FitConfig.shading``); zeros (a frontal light) when not given.
        coef: (N, K, M) each hypothesis's own shape coefficients, or None: the hypotheses share the instance's
            (``FitConfig.hypothesis_codes``).
        tex_code: (N, K, Mt) each hypothesis's own texture codes, or None (as ``coef``).
        inv_focal: (N, K) the cameras' one over the focal length in NDC (:class:`NDCCameras`; an instance's K are
            equal), or None: weak perspective.
    """

    s: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor
    mask_loss: torch.Tensor
    pixel_loss: torch.Tensor
    weights: torch.Tensor
    poor_rounds: torch.Tensor
    light: torch.Tensor | None = None
    coef: torch.Tensor | None = None
    tex_code: torch.Tensor | None = None
    inv_focal: torch.Tensor | None = None

    def __post_init__(self):
        if self.light is None:
            self.light = self.s.new_zeros(*self.s.shape, 3)

    @property
    def n(self) -> int:
        return self.s.shape[0]

    @property
    def k(self) -> int:
        return self.s.shape[1]

    @classmethod
    def from_grid(cls, n: int, n_az: int, n_el: int, elevation: float | None, s: torch.Tensor, t: torch.Tensor,
                  dtype=torch.float32, device=None) -> "Multiplex":
        """Grid rotations for every instance with the given (N, K) scales and (N, K, 2) translations."""
        q = multiplex_grid(n_az, n_el, elevation, dtype=dtype, device=device)
        return cls.from_cameras(NDCCameras(s.to(dtype), t.to(dtype), q.expand(n, -1, -1)))

    @classmethod
    def from_cameras(cls, cameras: NDCCameras) -> "Multiplex":
        """Hypotheses with the given (N, K) cameras, uniform weights."""
        s, t, q = cameras.s, cameras.t, cameras.q
        n, k = s.shape
        z = torch.zeros(n, k, dtype=s.dtype, device=s.device)
        return cls(s=s.clone(), t=t.clone(), q=q.clone(), mask_loss=z.clone(), pixel_loss=z.clone(),
                   weights=torch.full((n, k), 1.0 / k, dtype=s.dtype, device=s.device),
                   poor_rounds=torch.zeros(n, k, dtype=torch.long, device=s.device),
                   inv_focal=None if cameras.inv_focal is None else cameras.inv_focal.clone())

    @property
    def cameras(self) -> NDCCameras:
        """(N, K) the hypotheses as cameras (views of ``s``, ``t``, ``q`` and ``inv_focal``)."""
        return NDCCameras(self.s, self.t, self.q, self.inv_focal)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def start_own_codes(self, coef: torch.Tensor, tex_code: torch.Tensor) -> None:
        """Give every hypothesis its own copy of its instance's (N, M) shape coefficients and (N, Mt) texture codes
        (``FitConfig.hypothesis_codes``)."""
        self.coef = coef[:, None].expand(-1, self.k, -1).clone()
        self.tex_code = tex_code[:, None].expand(-1, self.k, -1).clone()

    def best(self) -> torch.Tensor:
        """(N,) index of the highest-weight hypothesis per instance."""
        return self.weights.argmax(dim=1)

    def winners(self) -> "Multiplex":
        """A one-hypothesis multiplex of every instance's best hypothesis: its camera, light, losses and own codes."""
        rows, b = torch.arange(self.n, device=self.s.device), self.best()
        return Multiplex(**{name: x[rows, b][:, None].clone() for name, x in self.tensors().items()
                            if name != "weights"}, weights=self.weights.new_ones(self.n, 1))

    def best_cameras(self) -> NDCCameras:
        """(N,) the best hypothesis of every instance."""
        b = self.best()
        return self.cameras[torch.arange(self.n, device=b.device), b]

    def prune(self, keep: int, min_angle: float = 0.0) -> "Multiplex":
        """Keep ``keep`` high-weight hypotheses per instance (docs/conventions.md#pruning), weights renormalised.

        With ``min_angle > 0`` the choice is greedy non-maximum suppression: hypotheses are taken in order of
        weight, skipping any within ``min_angle`` degrees of one already kept (then, if fewer than ``keep``
        remain, the best of the skipped). The reference keeps the plain top-k, which after refinement are often
        neighbouring grid cells that converged to the same pose, leaving no alternative explanation (such as
        the depth-reversed twin) for the later, texture-aware rounds to choose.
        """
        if keep >= self.k:
            return self
        order = self.weights.argsort(dim=1, descending=True)
        if min_angle > 0:
            ang = self.pairwise_angles()
            rows = []
            for n in range(self.n):
                kept: list[int] = []
                for k in order[n].tolist():
                    if all(float(ang[n, k, j]) >= min_angle for j in kept):
                        kept.append(k)
                    if len(kept) == keep:
                        break
                for k in order[n].tolist():
                    if len(kept) == keep:
                        break
                    if k not in kept:
                        kept.append(k)
                rows.append(kept)
            idx = torch.tensor(rows, dtype=torch.long, device=self.s.device)
        else:
            idx = order[:, :keep]

        def take(x: torch.Tensor) -> torch.Tensor:
            ix = idx.view(idx.shape + (1,) * (x.dim() - 2)).expand(idx.shape + x.shape[2:])
            return x.gather(1, ix)

        kept = {name: take(x) for name, x in self.tensors().items()}
        kept["weights"] = kept["weights"] / kept["weights"].sum(1, keepdim=True)
        return Multiplex(**kept)

    @staticmethod
    def cat(multiplexes: list["Multiplex"]) -> "Multiplex":
        """The hypotheses of several multiplexes of the same N instances side by side, weights uniform."""
        names = set.intersection(*(set(m.tensors()) for m in multiplexes))
        cat = {name: torch.cat([m.tensors()[name] for m in multiplexes], dim=1) for name in names}
        cat["weights"] = torch.full_like(cat["weights"], 1.0 / cat["weights"].shape[1])
        return Multiplex(**cat)

    def pairwise_angles(self) -> torch.Tensor:
        """(N, K, K) rotation angles in degrees between the hypotheses of each instance."""
        return rotation_error_deg(self.q[:, :, None, :], self.q[:, None, :, :])


def softmin_weights(mask_loss: torch.Tensor, pixel_loss: torch.Tensor | None, peakiness: float = 20.0) -> torch.Tensor:
    """Softmin weights (docs/conventions.md#softmin-weights) over the last dimension, from detached losses.

    Each loss is min-max normalised over the hypotheses, the two are averaged 0.5/0.5, normalised again and
    passed through ``softmax(-peakiness * r)``: the temperature adapts to the spread of the losses.

    Args:
        mask_loss: (..., K); pixel_loss: (..., K) or None (mask only, U-CMR-noTex).
    Returns:
        (..., K) weights summing to 1.
    """
    return torch.softmax(-peakiness * normalised_losses(mask_loss, pixel_loss), dim=-1)


def range_normalise(x: torch.Tensor, eps: float) -> torch.Tensor:
    """``(x - min) / (max - min + eps)`` over the last dimension."""
    lo = x.min(dim=-1, keepdim=True).values
    hi = x.max(dim=-1, keepdim=True).values
    return (x - lo) / (hi - lo + eps)


def normalised_losses(mask_loss: torch.Tensor, pixel_loss: torch.Tensor | None) -> torch.Tensor:
    """The softmin's combined loss r in [0, 1] over the last dimension (0 = the best hypothesis), detached.

    Args:
        mask_loss: (..., K); pixel_loss: (..., K) or None.
    Returns:
        (..., K)
    """
    c = range_normalise(mask_loss.detach(), 1e-4)
    if pixel_loss is not None:
        c = 0.5 * c + 0.5 * range_normalise(pixel_loss.detach(), 1e-4)
    return range_normalise(c, 1e-6)


def axis_angle_to_quat(omega: torch.Tensor) -> torch.Tensor:
    """Unit quaternions of axis-angle vectors, smooth at zero.

    Args:
        omega: (..., 3) radians.
    Returns:
        (..., 4)
    """
    theta2 = omega.pow(2).sum(-1, keepdim=True)
    theta = (theta2 + 1e-24).sqrt()
    half = 0.5 * theta
    # sin(theta/2)/theta with its series near zero so gradients at omega = 0 are exact (= 1/2).
    k = torch.where(theta2 < 1e-8, 0.5 - theta2 / 48.0, torch.sin(half) / theta)
    return torch.cat((torch.cos(half), k * omega), dim=-1)


def zero_offsets(B: int, K: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Zero offsets d_rot (B, K, 3), d_trans (B, K, 2), d_scale (B, K), requiring gradients: one camera step's
    variables for :func:`offset_cameras`."""
    kw = dict(dtype=dtype, device=device, requires_grad=True)
    return torch.zeros(B, K, 3, **kw), torch.zeros(B, K, 2, **kw), torch.zeros(B, K, **kw)


def offset_cameras(cameras: NDCCameras, d_rot: torch.Tensor, d_trans: torch.Tensor,
                   d_scale: torch.Tensor) -> NDCCameras:
    """Cameras moved by the offsets every camera step optimises: a rotation left-multiplied in the camera frame,
    a translation added, a log-scale.

    Args:
        cameras: (...) cameras; d_rot: (..., 3) axis-angle, d_trans: (..., 2), d_scale: (...).
    Returns:
        ``(s exp(d_scale), t + d_trans, axis_angle_to_quat(d_rot) q)``; q is not renormalised.
    """
    return cameras.with_poses(cameras.s * torch.exp(d_scale), cameras.t + d_trans,
                              quat_mul(axis_angle_to_quat(d_rot), cameras.q))


def render_hypotheses(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, settings: RenderSettings,
                      face_textures: torch.Tensor | None = None, flip: bool = False, lighting: Lighting | None = None):
    """Render every instance under each of its hypotheses.

    Args:
        verts: (B, V, 3) object-frame shapes, or (B, K, V, 3) one per hypothesis.
        faces: (F, 3)
        cameras: (B, K) NDC cameras.
        settings: size, blur and culling; the fit takes ``FitConfig.render_settings``, the amortisation its own
            (``learn.decoder.MeshDecoder.settings``).
        face_textures: (B, F, T*T, 3), (B, K, F, T*T, 3) or None.
        flip: render with the reflection cameras of docs/conventions.md#reflection (the mirrored image of the mirrored object).
        lighting: each hypothesis's light (mirrored with ``flip``) and the normals, (B, F, T*T, 3) or (B, K, F, T*T, 3)
            one per hypothesis: the face textures are shaded (:mod:`deformable.shading`; without normals, ``verts``
            must be (B, V, 3)). None: unshaded (albedo).
    Returns:
        alpha (B, K, S, S) and rgb (B, K, S, S, 3) or None.
    """
    B, K = cameras.shape
    cams = cameras.reshape(-1)
    if flip:
        cams = cams.flipped()
    V = verts.shape[-2]
    v = (verts if verts.dim() == 4 else verts[:, None]).expand(B, K, V, 3).reshape(B * K, V, 3)
    proj = cams.project(v)
    tex = None
    if face_textures is not None:
        ft = face_textures if face_textures.dim() == 5 else face_textures[:, None]
        tex = ft.expand(B, K, *ft.shape[2:]).reshape(B * K, *ft.shape[2:])
        if lighting is not None:
            normals = lighting.normals
            if normals is None:
                if verts.dim() != 3:
                    raise ValueError("shading per-hypothesis shapes needs their normals (Lighting.normals)")
                normals = texel_normals(verts, faces, texels_per_edge(tex.shape[2]))
            light = mirror_lights(lighting.light) if flip else lighting.light
            rotations = cams.rotations().reshape(B, K, 3, 3)
            weights = lighting.normal_weights
            if normals.dim() == 5:              # (B, K, F, TT, 3): each hypothesis its own shape
                normals, rotations, light = normals.flatten(0, 1), rotations.reshape(B * K, 1, 3, 3), light.reshape(B * K, 1, 3)
                weights = None if weights is None else weights.reshape(B * K, 1)
            shade = lambertian_shading(normals, rotations, light, weights)
            tex = tex * shade.reshape(B * K, *shade.shape[2:], 1)
    S = settings.image_size
    out = soft_rasterize(proj, faces, S, sigma=settings.sigma, gamma=settings.gamma, face_textures=tex,
                         cull_backfaces=settings.cull_backfaces)
    alpha = out.alpha.reshape(B, K, S, S)
    rgb = None if out.rgb is None else out.rgb.reshape(B, K, S, S, -1)
    return alpha, rgb


def hypothesis_losses(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, settings: RenderSettings,
                      face_textures: torch.Tensor | None, data: PreparedBatch, rows: torch.Tensor, w_ssim: float,
                      flip: bool, lighting: Lighting | None = None, flip_shapes=None):
    """The fit's per-hypothesis mask and pixel losses (docs/conventions.md#losses) of every instance ``rows`` of
    ``data`` under each of its hypotheses.

    Args:
        verts, faces, cameras, settings, face_textures, lighting: as :func:`render_hypotheses`; cameras (B, K).
        data: the crops at ``settings.image_size``; rows: (B,) the rendered instances' rows of it.
        w_ssim: the SSIM term's weight in the pixel loss.
        flip: average in the flip-camera pixel loss (docs/conventions.md#reflection).
        flip_shapes: ``(verts, lighting)`` of the instances' mirror images (an asymmetric pose mirrored) for the
            flip-camera render, or None: ``verts`` and ``lighting`` (a symmetric shape is its own mirror image).
    Returns:
        mask loss (B, K), pixel loss (B, K) (zeros without textures) and the silhouettes (B, K, S, S).
    """
    alpha, rgb = render_hypotheses(verts, faces, cameras, settings, face_textures, lighting=lighting)
    masks, dts = data.masks[rows, None], data.dts[rows, None]
    lm = mask_loss(alpha, masks, dts)
    if face_textures is None:
        return lm, torch.zeros_like(lm), alpha
    images = data.images[rows].permute(0, 2, 3, 1)[:, None]                    # (B, 1, S, S, 3)
    lp = pixel_l1_loss(rgb, images, masks) + w_ssim * ssim_loss(rgb, images, masks)
    if flip:
        v_f, light_f = (verts, lighting) if flip_shapes is None else flip_shapes
        _, rgb_f = render_hypotheses(v_f, faces, cameras, settings, face_textures, flip=True, lighting=light_f)
        images_f, masks_f = images.flip(-2), masks.flip(-1)
        lp_f = pixel_l1_loss(rgb_f, images_f, masks_f) + w_ssim * ssim_loss(rgb_f, images_f, masks_f)
        lp = 0.5 * (lp + lp_f)
    return lm, lp, alpha


@torch.no_grad()
def moment_matched_scale_translation(verts: torch.Tensor, faces: torch.Tensor, q: torch.Tensor, masks: torch.Tensor,
                                     image_size: int = 64, sigma: float = 1e-3):
    """Scale and translation of each hypothesis from the mask's area and centroid.

    Each rotation's silhouette is rendered once at a reference scale; its area grows with ``s^2`` and its
    centroid moves with ``t``, so matching the mask's zeroth and first moments gives (s, t) in closed form.

    Args:
        verts: (V, 3) one shape; faces: (F, 3); q: (K, 4) rotations; masks: (N, S, S) target masks (any S).
    Returns:
        s (N, K), t (N, K, 2)
    """
    K = q.shape[0]
    s0 = 0.5 / verts.abs().max().clamp_min(1e-6)
    proj = NDCCameras(s0.expand(K), torch.zeros(K, 2, dtype=verts.dtype), q).project(verts)
    # Front faces only, whatever FitConfig.cull_backfaces says: they cover a closed template's outline at half the
    # cost, and the area and centroid taken here only start the scale and translation that the fit's losses (where
    # the seams between front faces cost accuracy) then refine.
    alpha = soft_rasterize(proj, faces, image_size, sigma=sigma, cull_backfaces=True).alpha   # (K, S0, S0)
    area_k, cen_k = image_moments(alpha)
    area_m, cen_m = image_moments(masks.to(verts.dtype))
    ratio = (area_m[:, None] / area_k[None].clamp_min(1e-8)).sqrt()            # (N, K)
    s = s0 * ratio
    t = cen_m[:, None, :] - ratio[..., None] * cen_k[None]
    return s, t


@torch.no_grad()
def silhouette_matched_cameras(verts: torch.Tensor, faces: torch.Tensor, q: torch.Tensor, masks: torch.Tensor,
                               max_roll: float = 60.0, roll_step: float = 15.0, image_size: int = 64,
                               grid: int = 32, reach: float = 1.6, sigma: float = 1e-4):
    """Each grid rotation turned about the viewing axis to the roll whose silhouette best matches each mask.

    The grid (docs/conventions.md#multiplex-grid) has no in-plane rotation, but objects in photos are tilted (a perched
    bird's body, a camera held askew); a grid view without the right roll explains a tilted outline with a wrong
    azimuth or elevation instead. Rolling a camera rolls its silhouette in the image, so each grid view's template
    silhouette is rendered once and compared with every mask at in-plane angles up to ``max_roll``, both resampled in
    their moment frames (centroid, sqrt of the area): a dice score per (instance, view, roll) from one matrix
    product. Scale and translation then match the mask's area and centroid in closed form.

    Args:
        verts: (V, 3) one shape; faces: (F, 3); q: (K, 4) grid rotations; masks: (N, S, S) target masks;
        max_roll, roll_step: in-plane angles tried, degrees: every ``roll_step`` within +-``max_roll`` (a full
            circle lets views of other sides match upside down); grid, reach: the moment-frame comparison's samples;
        sigma: the template silhouettes' blur, a third of a pixel at 64 px so that their areas are a mask's.
    Returns:
        s (N, K), t (N, K, 2), q (N, K, 4) with ``q[n, k] = q_z(roll) q[k]``, and the dice score (N, K).
    """
    K = q.shape[0]
    dt = verts.dtype
    s0 = 0.5 / verts.abs().max().clamp_min(1e-6)
    proj = NDCCameras(s0.expand(K), torch.zeros(K, 2, dtype=dt, device=verts.device), q).project(verts)
    # front faces only, as in moment_matched_scale_translation: a starting point scored by moments and dice
    alpha = soft_rasterize(proj, faces, image_size, sigma=sigma, cull_backfaces=True).alpha   # (K, S0, S0)
    area_k, cen_k = image_moments(alpha)
    area_m, cen_m = image_moments(masks.to(dt))
    n_side = int(max_roll // roll_step)
    phi = torch.deg2rad(torch.arange(-n_side, n_side + 1, dtype=dt, device=verts.device) * roll_step)
    rolls = phi.numel()
    c, s_ = torch.cos(phi), torch.sin(phi)
    rot = torch.stack((torch.stack((c, -s_), -1), torch.stack((s_, c), -1)), -2)            # (R, 2, 2) image roll
    # the rolled silhouette at offset u from its centroid is the unrolled one at rot^T u
    T = moment_frame_samples(alpha.repeat_interleave(rolls, 0), cen_k.repeat_interleave(rolls, 0),
                            area_k.sqrt().repeat_interleave(rolls, 0), rot.transpose(1, 2).repeat(K, 1, 1),
                            grid, reach).reshape(K * rolls, -1)
    M = moment_frame_samples(masks.to(dt), cen_m, area_m.sqrt(), None, grid, reach).reshape(masks.shape[0], -1)
    dice = 2 * (M @ T.T) / ((M * M).sum(1, keepdim=True) + (T * T).sum(1)[None]).clamp_min(1e-8)
    dice = dice.reshape(-1, K, rolls)
    score, best = dice.max(-1)                                                               # (N, K)
    ang = phi[best]
    zero = torch.zeros_like(ang)
    q_roll = quat_mul(quat_from_azelcr(zero, zero, ang), q[None].expand(masks.shape[0], -1, -1))
    ratio = (area_m[:, None] / area_k[None].clamp_min(1e-8)).sqrt()
    cen_rolled = (rot[best] @ cen_k[None, :, :, None].expand(masks.shape[0], -1, -1, -1))[..., 0]  # (N, K, 2)
    t = cen_m[:, None, :] - ratio[..., None] * cen_rolled
    return s0 * ratio, t, q_roll, score


@torch.no_grad()
def roll_dice_gain(verts: torch.Tensor, faces: torch.Tensor, q: torch.Tensor, masks: torch.Tensor,
                   max_roll: float = 60.0) -> torch.Tensor:
    """How much better each mask matches the template's grid views when they may also roll in the image.

    The evidence that a collection's objects are tilted (``FitConfig.init_max_roll``): an upright object's mask is
    matched about as well by the unrolled grid as by a rolled one, a tilted one's clearly better rolled. One
    instance's gain is noisy (a roll also makes up for a grid view's azimuth or elevation step), a collection's
    median is not.

    Args:
        verts: (V, 3) one shape; faces: (F, 3); q: (K, 4) grid rotations; masks: (N, S, S) target masks;
        max_roll: the rolls tried, degrees, as in :func:`silhouette_matched_cameras`.
    Returns:
        (N,) the dice of each mask's best rolled view less that of its best unrolled view (>= 0).
    """
    _, _, _, rolled = silhouette_matched_cameras(verts, faces, q, masks, max_roll=max_roll)
    _, _, _, upright = silhouette_matched_cameras(verts, faces, q, masks, max_roll=0.0)
    return rolled.amax(1) - upright.amax(1)
