"""Pictures of a prediction: the textured mesh from the predicted view, overlaid on the input, and novel views.

Novel views turn the object about its own up axis (+Z, the template frame) in front of the predicted camera:
``R_k = R_pred R_z(theta_k)``, centred in the frame at the predicted scale, so they show the sides and back the
photo does not.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from deformable.cameras import CropTransform, NDCCameras, PixelCamera, matrix_to_quat, quat_from_axis_angle, quat_to_matrix

from .decoder import MeshDecoder

__all__ = ["render_rgba", "turntable_rotations", "render_prediction_views", "save_png"]


@torch.no_grad()
def render_rgba(decoder: MeshDecoder, verts: np.ndarray, uv: np.ndarray, s: float, t, q, size: int,
                sigma: float | None = None) -> np.ndarray:
    """Textured render under an NDC camera.

    Args:
        verts: (V, 3); uv: (H_uv, W_uv, 3) in [0, 1]; s, t (2,), q (4,): NDC camera of a ``size`` px frame.
    Returns:
        (size, size, 4) float32 RGBA (colour not premultiplied).
    """
    dev = decoder.device
    v = torch.as_tensor(np.asarray(verts), dtype=torch.float32, device=dev)[None]
    tex = torch.as_tensor(np.asarray(uv), dtype=torch.float32, device=dev).permute(2, 0, 1)[None]
    cam = NDCCameras(torch.tensor([float(s)], dtype=torch.float32, device=dev),
                     torch.as_tensor(np.asarray(t, dtype=np.float32), device=dev).reshape(1, 2),
                     torch.as_tensor(np.asarray(q, dtype=np.float32), device=dev).reshape(1, 4))
    sig = sigma if sigma is not None else 0.25 * (2.0 / size) ** 2  # an edge about a quarter pixel wide
    alpha, rgb = decoder.render(v, tex, cam, decoder.settings(size, sigma=sig, cull_backfaces=False))
    return torch.cat((rgb[0], alpha[0, ..., None]), dim=-1).clamp(0, 1).cpu().numpy()


def turntable_rotations(R: np.ndarray, degrees=(90.0, 180.0)) -> list[np.ndarray]:
    """``R R_z(theta)`` for each angle: the object turned about its up axis before the predicted camera."""
    out = []
    for d in degrees:
        Rz = quat_to_matrix(quat_from_axis_angle((0.0, 0.0, 1.0), torch.tensor(math.radians(d), dtype=torch.float64)))
        out.append(np.asarray(R, dtype=np.float64) @ Rz.numpy())
    return out


def _over(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    a = rgba[..., 3:]
    return rgba[..., :3] * a + background * (1.0 - a)


def render_prediction_views(decoder: MeshDecoder, verts: np.ndarray, uv: np.ndarray, camera: PixelCamera,
                            crop: CropTransform, crop_image: np.ndarray | None = None, size: int = 256,
                            novel_degrees=(90.0, 180.0)) -> dict[str, np.ndarray]:
    """The standard set of pictures of a prediction.

    Args:
        verts, uv: the predicted mesh and UV texture.
        camera: predicted camera (original pixels); crop: the window the pictures frame.
        crop_image: (S, S, 3) the input crop at any resolution, for the overlay (resized to ``size``).
        size: picture side in pixels.
    Returns:
        name -> (size, size, 3) float RGB on white: ``predicted_view``, ``overlay`` (when ``crop_image`` is given),
        and ``novel_<deg>`` for each turntable angle.
    """
    import cv2

    frame = CropTransform(crop.x0, crop.y0, crop.side, int(size))
    s, t, q = frame.camera_to_ndc(camera)
    white = np.ones((size, size, 3), dtype=np.float32)
    out = {}
    rgba = render_rgba(decoder, verts, uv, s, t, q, size)
    out["predicted_view"] = _over(rgba, white)
    if crop_image is not None:
        bg = cv2.resize(np.asarray(crop_image, dtype=np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
        half = rgba.copy()
        half[..., 3] *= 0.7
        out["overlay"] = _over(half, bg)
    for deg, R in zip(novel_degrees, turntable_rotations(camera.R, novel_degrees)):
        qn = matrix_to_quat(torch.as_tensor(R)).numpy()
        out[f"novel_{int(round(deg))}"] = _over(render_rgba(decoder, verts, uv, s, np.zeros(2), qn, size), white)
    return out


def save_png(path: str | Path, img: np.ndarray) -> None:
    """Write (H, W) or (H, W, 3) float in [0, 1] as an 8-bit PNG."""
    from PIL import Image

    a = (np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(a).save(path)
