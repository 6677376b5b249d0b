"""The shared image encoder of f and g: ResNet-18 in plain torch, then a conv to a 4 x 4 x 256 latent.

The layout follows docs/conventions.md#networks. Input images are **RGB** in [0, 1] (what :mod:`fitter.inputs.collection`
decodes; the reference fed BGR images to RGB statistics, a channel swap a pretrained network would not expect) and are
normalised inside the encoder with the ImageNet RGB statistics ``mean = (0.485, 0.456, 0.406)``,
``std = (0.229, 0.224, 0.225)``, so a user's local torchvision ResNet-18 weights file sees the input it was trained on.

The ResNet stem and stages reduce an ``S x S`` crop by 32 (128 px -> 4 x 4 x 512). The reference (256 px -> 8 x 8)
then applies a 4 x 4 stride-2 conv to 256 channels; here the final conv is chosen from the input size so the latent
is always ``256 x 4 x 4``: stride 2 (kernel 4) while the feature map is larger than 4, stride 1 (kernel 3) at 4,
and an adaptive average pool for anything else (e.g. 2 x 2 at 64 px is repeated to 4 x 4).

Weights are randomly initialised (He init for the ResNet, N(0, 0.02) for the final conv as the reference). Nothing is
downloaded; :func:`load_resnet_weights` reads a local file whose keys follow torchvision's ``resnet18`` naming.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "BasicBlock", "ResNet18", "Encoder", "load_resnet_weights"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """The ResNet-18 block: two 3x3 convs with BatchNorm and an identity (or 1x1 projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)), inplace=True)


class ResNet18(nn.Module):
    """ResNet-18 conv1 ... layer4 (no pooling head), parameter names as torchvision's.

    Args:
        width: channels of the first stage (64 in ResNet-18; smaller values make a fast test network).
    """

    def __init__(self, width: int = 64):
        super().__init__()
        w = int(width)
        if w < 1:
            raise ValueError(f"ResNet18 width must be >= 1, got {width}")
        self.out_channels = 8 * w
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) normalised images -> (B, 8 * width, ceil(S / 32), ceil(S / 32))."""
        x = self.maxpool(F.relu(self.bn1(self.conv1(x)), inplace=True))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def _feature_side(size: int) -> int:
    s = int(size)
    for k, st, p in ((7, 2, 3), (3, 2, 1), (3, 1, 1), (3, 2, 1), (3, 2, 1), (3, 2, 1)):  # conv1, maxpool, layers
        s = (s + 2 * p - k) // st + 1
    return s


class Encoder(nn.Module):
    """Image -> latent ``z`` (B, C, 4, 4), C = ``latent_channels`` (256 as the reference).

    Args:
        size: input crop side S in pixels (sets the final conv, see the module docstring).
        width: ResNet first-stage width (64 = ResNet-18).
        latent_channels: channels of z.
        weights: optional local file of ResNet-18 weights (torchvision key names), see :func:`load_resnet_weights`.
    """

    LATENT_SIDE = 4

    def __init__(self, size: int = 128, width: int = 64, latent_channels: int = 256, weights: str | Path | None = None):
        super().__init__()
        if size < 32:
            raise ValueError(f"Encoder input size must be >= 32 px, got {size}")
        self.size = int(size)
        self.resnet = ResNet18(width)
        if weights is not None:
            load_resnet_weights(self.resnet, weights)
        side = _feature_side(self.size)
        stride2 = side > self.LATENT_SIDE
        self.conv = nn.Conv2d(self.resnet.out_channels, latent_channels, 4 if stride2 else 3, 2 if stride2 else 1, 1)
        self.bn = nn.BatchNorm2d(latent_channels)
        nn.init.normal_(self.conv.weight, 0.0, 0.02)
        nn.init.zeros_(self.conv.bias)
        self.latent_channels = int(latent_channels)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def latent_dim(self) -> int:
        """Length of the flattened latent, C * 4 * 4 (4096 for C = 256)."""
        return self.latent_channels * self.LATENT_SIDE ** 2

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode crops.

        Args:
            images: (B, 3, S, S) RGB in [0, 1].
        Returns:
            (B, C, 4, 4) latent.
        """
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"Encoder expects (B, 3, S, S) RGB images, got {tuple(images.shape)}")
        x = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
        z = F.leaky_relu(self.bn(self.conv(self.resnet(x))), 0.2)
        if z.shape[-1] != self.LATENT_SIDE or z.shape[-2] != self.LATENT_SIDE:
            z = F.adaptive_avg_pool2d(z, self.LATENT_SIDE)
        return z


def load_resnet_weights(resnet: ResNet18, path: str | Path) -> None:
    """Load local ResNet-18 weights (e.g. a torchvision ``resnet18`` state dict saved with ``torch.save``).

    Keys may carry a ``module.`` / ``resnet.`` / ``encoder.resnet.`` prefix; the classifier (``fc.*``) is ignored.

    Raises:
        ValueError naming the file when it cannot be read or its tensors do not fit this network.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such weights file")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a corrupt or foreign file: name it
        raise ValueError(f"{path}: cannot be read as torch weights ({type(e).__name__}: {e})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(sd).__name__}")
    clean = {}
    for k, v in sd.items():
        for prefix in ("module.", "encoder.resnet.", "resnet."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        if not k.startswith("fc."):
            clean[k] = v
    own = resnet.state_dict()
    missing = sorted(set(own) - set(clean))
    bad = sorted(k for k in own if k in clean and tuple(clean[k].shape) != tuple(own[k].shape))
    if missing or bad:
        detail = (f"missing {missing[:3]}" if missing else "") + (f" shape mismatch {bad[:3]}" if bad else "")
        raise ValueError(f"{path}: not ResNet-18 weights of width {resnet.out_channels // 8}: {detail.strip()}")
    resnet.load_state_dict({k: clean[k] for k in own}, strict=True)
