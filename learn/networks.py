"""The amortised predictors f (shape + texture) and g (camera) on a shared encoder (docs/conventions.md#networks).

f predicts the instance in the *fitted morphable model's* coordinates, so its output is exactly what a fit RUN
stores per instance (:class:`fitter.model.InstanceState`) and the fitter can continue from it:

* shape head: FC 4096 -> 200 -> 200 (BatchNorm, LeakyReLU 0.2), then linear layers to the ``M`` basis coefficients
  and to the symmetric residual over the ``P + L`` free vertices (:mod:`deformable.symmetry`; the full shape is the
  mirror-completed ``mean + coef @ basis + residual``, symmetric by construction).
* texture head: the same MLP to the ``Mt`` texture-basis codes, plus optionally a small up-convolution decoder to a
  residual UV image in logit space (added to ``tex_mean + code @ tex_basis``), initialised to zero.
* g, the camera head: FC 4096 -> 200 -> 200, then scale ``relu(lin + scale_bias) + 1e-6``, translation ``lin`` and a
  unit quaternion, an NDC camera of the input crop (:mod:`deformable.cameras`). The quaternion is either
  ``normalise(lin)`` (``rotation="quat"``, as the reference) or comes from the continuous 6-D representation of Zhou et al.
  (CVPR 2019; ``rotation="6d"``): two 3-vectors, Gram-Schmidt to a rotation matrix, then its quaternion. Unit
  quaternions have a discontinuity in any 4-D regression target (q and -q), which the 6-D form avoids; the loss
  (``1 - |q . q*|``) is the same either way.

The residual layer's bias starts at zero, so an untrained f predicts the mean shape; the reference leaves PyTorch's
random bias there, a fixed random offset of up to 0.07 per coordinate that no input explains.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from deformable.cameras import NDCCameras, base_quaternion, matrix_to_quat, quat_normalize, quat_to_matrix

from .encoder import Encoder

__all__ = ["NetConfig", "Prediction", "ShapeHead", "TextureHead", "CameraHead", "AmortizedNet", "rotation_6d_to_matrix"]


@dataclass
class NetConfig:
    """Sizes of the networks (saved with the weights).

    Attributes:
        n_modes: shape-basis coefficients M (the RUN's active modes).
        n_free: free vertices P + L of the template.
        n_tex_modes: texture-basis codes Mt.
        uv_size: (H, W) of the RUN's UV textures.
        size: input crop side in pixels.
        width: ResNet first-stage width (64 = ResNet-18).
        latent_channels: encoder latent channels (256).
        hidden: head MLP width (200).
        uv_residual: predict a residual UV image besides the codes.
        scale_bias: initial NDC scale of g (set to the training targets' mean).
        weights: optional local ResNet-18 weights file for the encoder.
        rotation: "quat" (normalised 4-vector, as the reference) or "6d" (Gram-Schmidt of two 3-vectors).
    """

    n_modes: int
    n_free: int
    n_tex_modes: int
    uv_size: tuple[int, int]
    size: int = 128
    width: int = 64
    latent_channels: int = 256
    hidden: int = 200
    uv_residual: bool = False
    scale_bias: float = 0.8
    weights: str | None = None
    rotation: str = "6d"

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "NetConfig":
        d = dict(d)
        d["uv_size"] = tuple(d["uv_size"])
        return cls(**d)


@dataclass
class Prediction:
    """One forward pass over a batch of B crops.

    Attributes:
        coef: (B, M) shape-basis coefficients.
        residual: (B, P+L, 3) free-vertex residuals.
        tex_code: (B, Mt) texture codes.
        tex_residual: (B, 3, H, W) UV logit residual, or None.
        s: (B,) NDC scale; t: (B, 2) NDC translation; q: (B, 4) unit quaternions (w, x, y, z).
    """

    coef: torch.Tensor
    residual: torch.Tensor
    tex_code: torch.Tensor
    tex_residual: torch.Tensor | None
    s: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor

    @property
    def cameras(self) -> NDCCameras:
        """(B,) the predicted NDC cameras."""
        return NDCCameras(self.s, self.t, self.q)

    def detach(self) -> "Prediction":
        return Prediction(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name).detach())
                             for f in dataclasses.fields(self)})

    def select(self, rows) -> "Prediction":
        return Prediction(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[rows])
                             for f in dataclasses.fields(self)})

    @staticmethod
    def cat(preds: list["Prediction"]) -> "Prediction":
        out = {}
        for f in dataclasses.fields(Prediction):
            xs = [getattr(p, f.name) for p in preds]
            out[f.name] = None if xs[0] is None else torch.cat(xs, dim=0)
        return Prediction(**out)


def _mlp(c_in: int, hidden: int) -> nn.Sequential:
    layers = nn.Sequential(
        nn.Linear(c_in, hidden), nn.BatchNorm1d(hidden), nn.LeakyReLU(0.2),
        nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.LeakyReLU(0.2),
    )
    for m in layers:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02)
            nn.init.zeros_(m.bias)
    return layers


class ShapeHead(nn.Module):
    """Latent -> (coefficients (B, M), residual (B, P+L, 3))."""

    def __init__(self, latent_dim: int, n_modes: int, n_free: int, hidden: int = 200):
        super().__init__()
        self.mlp = _mlp(latent_dim, hidden)
        self.n_modes, self.n_free = int(n_modes), int(n_free)
        self.coef = nn.Linear(hidden, max(1, self.n_modes))
        self.residual = nn.Linear(hidden, 3 * self.n_free)
        nn.init.normal_(self.coef.weight, 0.0, 0.02)
        nn.init.zeros_(self.coef.bias)
        nn.init.normal_(self.residual.weight, 0.0, 1e-4)
        nn.init.zeros_(self.residual.bias)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.mlp(z)
        return self.coef(h)[:, : self.n_modes], self.residual(h).view(-1, self.n_free, 3)


class TextureHead(nn.Module):
    """Latent -> (codes (B, Mt), residual UV logits (B, 3, H, W) or None)."""

    def __init__(self, latent_dim: int, n_tex_modes: int, uv_size: tuple[int, int], hidden: int = 200,
                 uv_residual: bool = False, latent_channels: int = 256):
        super().__init__()
        self.mlp = _mlp(latent_dim, hidden)
        self.n_tex_modes = int(n_tex_modes)
        self.code = nn.Linear(hidden, max(1, self.n_tex_modes))
        nn.init.normal_(self.code.weight, 0.0, 0.02)
        nn.init.zeros_(self.code.bias)
        self.uv_size = tuple(int(v) for v in uv_size)
        self.decoder = None
        if uv_residual:
            # a small decoder from the 4 x 4 latent, bilinearly resized to the UV aspect: it only has to add
            # what the low-rank basis cannot, so its last conv starts at zero (the prediction starts at the basis)
            c = min(64, latent_channels)
            self.decoder = nn.Sequential(
                nn.Conv2d(latent_channels, c, 3, 1, 1), nn.BatchNorm2d(c), nn.LeakyReLU(0.2),
                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                nn.Conv2d(c, c // 2, 3, 1, 1), nn.BatchNorm2d(c // 2), nn.LeakyReLU(0.2),
                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                nn.Conv2d(c // 2, 3, 3, 1, 1),
            )
            nn.init.zeros_(self.decoder[-1].weight)
            nn.init.zeros_(self.decoder[-1].bias)

    def forward(self, z_flat: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        code = self.code(self.mlp(z_flat))[:, : self.n_tex_modes]
        if self.decoder is None:
            return code, None
        H, W = self.uv_size
        r = self.decoder(F.interpolate(z, size=(max(1, H // 4), max(1, W // 4)), mode="bilinear", align_corners=False))
        return code, F.interpolate(r, size=(H, W), mode="bilinear", align_corners=False)


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): columns ``b1 = n(a1)``, ``b2 = n(a2 - (b1 . a2) b1)``, ``b3 = b1 x b2`` (Zhou et al.)."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = F.normalize(a1, dim=-1, eps=1e-8)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


class CameraHead(nn.Module):
    """g: latent -> NDC camera (s (B,), t (B, 2), q (B, 4) unit)."""

    def __init__(self, latent_dim: int, hidden: int = 200, scale_bias: float = 0.8, rotation: str = "6d"):
        super().__init__()
        if rotation not in ("quat", "6d"):
            raise ValueError(f"rotation must be 'quat' or '6d', got {rotation!r}")
        self.rotation = rotation
        self.mlp = _mlp(latent_dim, hidden)
        self.scale = nn.Linear(hidden, 1)
        self.trans = nn.Linear(hidden, 2)
        self.quat = nn.Linear(hidden, 4 if rotation == "quat" else 6)
        for m in (self.scale, self.trans, self.quat):
            nn.init.normal_(m.weight, 0.0, 0.02)
            nn.init.zeros_(m.bias)
        self.scale_bias = float(scale_bias)
        with torch.no_grad():  # start at the head-on view, well away from the normalisations' singularities
            q0 = base_quaternion()
            if rotation == "quat":
                self.quat.bias.copy_(q0)
            else:
                R0 = quat_to_matrix(q0)
                self.quat.bias.copy_(torch.cat((R0[:, 0], R0[:, 1])))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.mlp(z)
        s = F.relu(self.scale(h)[:, 0] + self.scale_bias) + 1e-6
        r = self.quat(h)
        q = quat_normalize(r) if self.rotation == "quat" else matrix_to_quat(rotation_6d_to_matrix(r))
        return s, self.trans(h), q


class AmortizedNet(nn.Module):
    """Encoder + f + g.

    Args:
        config: :class:`NetConfig`.
    """

    def __init__(self, config: NetConfig):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config.size, config.width, config.latent_channels, config.weights)
        d = self.encoder.latent_dim
        self.shape = ShapeHead(d, config.n_modes, config.n_free, config.hidden)
        self.texture = TextureHead(d, config.n_tex_modes, config.uv_size, config.hidden, config.uv_residual,
                                   config.latent_channels)
        self.camera = CameraHead(d, config.hidden, config.scale_bias, config.rotation)

    def forward(self, images: torch.Tensor) -> Prediction:
        """Predict instances from crops.

        Args:
            images: (B, 3, S, S) RGB in [0, 1], S = ``config.size`` (square crops as :mod:`fitter.inputs.preprocess`).
        Returns:
            :class:`Prediction`
        """
        if images.shape[-1] != self.config.size or images.shape[-2] != self.config.size:
            raise ValueError(f"AmortizedNet expects {self.config.size} px crops, got {tuple(images.shape[-2:])}")
        z = self.encoder(images)
        zf = z.flatten(1)
        coef, residual = self.shape(zf)
        code, tex_res = self.texture(zf, z)
        s, t, q = self.camera(zf)
        return Prediction(coef=coef, residual=residual, tex_code=code, tex_residual=tex_res, s=s, t=t, q=q)
