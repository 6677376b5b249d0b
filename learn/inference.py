"""Single-image inference with the amortised f and g, and optional test-time refinement.

:class:`Predictor` bundles a trained network (``RUN/amortized/weights.pt``) with the RUN's morphable model and
template. From one photo it predicts the shape, the UV texture and a camera in the **original image's pixels**
(:class:`deformable.cameras.PixelCamera`, the ``cameras.json`` convention):

* with a mask, the crop is :func:`fitter.inputs.preprocess.square_crop` of the mask (the training framing);
* without one, the first crop is the whole image (a centred square of side ``max(H, W)``) or a given box; the
  predicted silhouette is then rendered, its box gives a second, object-centred crop (``recrop``), and the
  silhouette of the final prediction is reported as the object's mask.

``refine_steps > 0`` continues with the collection fitter (:mod:`learn.warmstart`): the learned model frozen, the
prediction's codes and a few camera hypotheses around g's camera, against the mask (or, without one, the predicted
silhouette, so only the colour term adds information).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from deformable import atomic
from deformable.cameras import CropTransform, PixelCamera, quat_normalize
from fitter.config import FitConfig
from fitter.model import InstanceState
from fitter.results.outputs import camera_to_file, instance_meshes, load_run_model, load_run_template, pixel_cameras
from fitter.inputs.preprocess import PreparedBatch, crop_image, mask_bbox, prepare_sample, square_crop

from .data import mirrored_code_map, on_white
from .decoder import MeshDecoder
from .networks import AmortizedNet, Prediction
from .train import TrainConfig, load_amortized_weights
from deformable.io import save_obj
from fitter.inputs.collection import read_image, read_mask
from .views import render_prediction_views, save_png
from fitter.results.evaluate import render_silhouette
from .warmstart import Refinement, refine_instances

__all__ = ["ImagePrediction", "Predictor", "mirror_average", "whole_image_crop", "predict_file"]


def mirror_average(pred: Prediction, pred_mirrored: Prediction, code_map: tuple[torch.Tensor, torch.Tensor]
                   ) -> Prediction:
    """Average a prediction with the one of the left-right mirrored crop, mapped back through the mirror.

    The category is bilaterally symmetric, so the mirrored crop is the image of the mirrored object under the flip camera
    (docs/conventions.md#reflection): its prediction, reflected back, is a second estimate of the same quantities,
    and their mean cancels the part of the network's error that is not mirror-symmetric. Shapes are symmetric and
    average as they are; the texture code maps back through ``code_map``
    (:func:`learn.data.mirrored_code_map`), the UV residual flips left-right, the camera through the flip
    camera, and the two rotations meet at their geodesic midpoint.

    Args:
        pred: prediction of B crops; pred_mirrored: of the same crops flipped left-right.
        code_map: (A (Mt, Mt), b (Mt,)) with ``c_mirror = A c + b``.
    Returns:
        The averaged :class:`Prediction`.
    """
    A, b = code_map
    m = pred_mirrored.cameras.flipped()
    s_m, t_m, q_m = m.s, m.t, m.q
    sign = torch.where((pred.q * q_m).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q_m.dtype)
    tex_res = None
    if pred.tex_residual is not None:
        tex_res = 0.5 * (pred.tex_residual + pred_mirrored.tex_residual.flip(-1))
    return Prediction(coef=0.5 * (pred.coef + pred_mirrored.coef),
                      residual=0.5 * (pred.residual + pred_mirrored.residual),
                      tex_code=0.5 * (pred.tex_code + pred_mirrored.tex_code @ A.T.to(pred.tex_code) + b.to(pred.tex_code)),
                      tex_residual=tex_res, s=0.5 * (pred.s + s_m), t=0.5 * (pred.t + t_m),
                      q=quat_normalize(pred.q + sign * q_m))


def whole_image_crop(hw: tuple[int, int], size: int) -> CropTransform:
    """The centred square window of side ``max(H, W)`` (the image padded on its short side)."""
    H, W = int(hw[0]), int(hw[1])
    side = float(max(H, W))
    return CropTransform(x0=0.5 * (W - side), y0=0.5 * (H - side), side=side, size=int(size))


@dataclass
class ImagePrediction:
    """What :meth:`Predictor.predict` returns for one image.

    Attributes:
        camera: predicted camera, original-image pixels.
        crop: the window the network saw last.
        verts: (V, 3) the mesh in the template frame; faces: (F, 3).
        uv: (H_uv, W_uv, 3) UV texture in [0, 1].
        silhouette: (H, W) soft silhouette of the prediction in the original image.
        mask_given: whether a mask framed the crop (otherwise ``silhouette`` is the reported object mask).
        codes: the prediction's morphable-model codes (batch of 1).
        seconds: wall time of the prediction (network passes, recrop, refinement).
        refined_steps: refinement passes run.
    """

    camera: PixelCamera
    crop: CropTransform
    verts: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    silhouette: np.ndarray
    mask_given: bool
    codes: Prediction
    seconds: float
    refined_steps: int = 0


class Predictor:
    """A trained (f, g) with the RUN's model.

    Args:
        net: the trained network (eval mode).
        decoder: the RUN's :class:`MeshDecoder`.
        fit_config: the RUN's :class:`FitConfig` (refinement schedule, fitting crop padding).
        train_config: the network's :class:`TrainConfig` (crop padding).
        mirror: average every prediction with the one of the mirrored crop (:func:`mirror_average`; two
            network passes).
    """

    def __init__(self, net: AmortizedNet, decoder: MeshDecoder, fit_config: FitConfig, train_config: TrainConfig,
                 mirror: bool = True):
        self.net, self.decoder, self.fit_config, self.train_config = net.eval(), decoder, fit_config, train_config
        self.device = decoder.device
        self.mirror = bool(mirror)
        self.code_map = mirrored_code_map(decoder.model.tex_mean, decoder.model.tex_basis)
        if net.config.n_modes != decoder.n_modes or net.config.n_free != decoder.sym.n_free:
            raise ValueError("the network was trained on another model (modes or vertices differ)")

    @property
    def size(self) -> int:
        return self.net.config.size

    @classmethod
    def load(cls, run_dir: str | Path, weights: str | Path | None = None, device="cpu", mirror: bool = True
             ) -> "Predictor":
        """From ``RUN`` and ``RUN/amortized/weights.pt`` (or ``weights``).

        Raises:
            ValueError naming the file when the RUN or the weights are missing or do not match.
        """
        run = Path(run_dir)
        if not (run / "model" / "model.npz").is_file():
            raise ValueError(f"{run / 'model' / 'model.npz'}: missing; {run} is not a fit RUN")
        net, meta = load_amortized_weights(Path(weights) if weights else run / "amortized" / "weights.pt", device)
        model, _, _ = load_run_model(run, device=device)
        fit_cfg = FitConfig.load(run / "config.json") if (run / "config.json").is_file() else FitConfig()
        dec = MeshDecoder(model, load_run_template(run), fit_cfg.texels, fit_cfg.sigma, fit_cfg.gamma, device=device)
        return cls(net, dec, fit_cfg, TrainConfig.from_json(meta["train_config"]), mirror=mirror)

    # ------------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_crops(self, images: torch.Tensor) -> Prediction:
        """Network pass over (B, 3, S, S) RGB crops in [0, 1] (S = ``self.size``), mirror-averaged if ``self.mirror``."""
        x = images.to(self.device, torch.float32)
        if not self.mirror:
            return self.net(x)
        both = self.net(torch.cat((x, x.flip(-1))))
        B = x.shape[0]
        half = [Prediction(**{f.name: (None if getattr(both, f.name) is None else getattr(both, f.name)[sl])
                              for f in dataclasses.fields(Prediction)})
                for sl in (slice(0, B), slice(B, 2 * B))]
        return mirror_average(half[0], half[1], self.code_map)

    def crop_tensor(self, image: np.ndarray, crop: CropTransform, mask: np.ndarray | None = None) -> torch.Tensor:
        """(H, W, 3) RGB in [0, 1] -> (1, 3, S, S) crop; with a mask (and a network trained with masked inputs)
        the background is whitened as in training."""
        img = np.clip(crop_image(image, crop, fill=1.0), 0.0, 1.0)
        x = torch.from_numpy(img).permute(2, 0, 1)[None]
        if mask is not None and self.train_config.mask_input > 0:
            m = torch.from_numpy(np.clip(crop_image(np.asarray(mask, dtype=np.float32), crop, fill=0.0), 0, 1))[None]
            x = on_white(x, m)
        return x.to(self.device)

    def crop_for_mask(self, mask: np.ndarray) -> CropTransform:
        return square_crop(mask, padding=self.train_config.padding, size=self.size)

    @torch.no_grad()
    def decode(self, pred: Prediction) -> tuple[torch.Tensor, torch.Tensor]:
        """Full vertices (B, V, 3) and UV images (B, 3, H, W) of predictions."""
        return (self.decoder.full_verts(pred.coef, pred.residual),
                self.decoder.textures(pred.tex_code, pred.tex_residual))

    @staticmethod
    def pixel_camera(pred: Prediction, crop: CropTransform, row: int = 0) -> PixelCamera:
        """The predicted NDC camera of a crop as a camera of the original image."""
        return crop.camera_from_ndc(float(pred.s[row]), pred.t[row].double().cpu().numpy(),
                                    pred.q[row].double().cpu().numpy())

    @torch.no_grad()
    def _silhouette_box(self, pred: Prediction, crop: CropTransform) -> np.ndarray | None:
        verts, _ = self.decode(pred)
        alpha, _ = self.decoder.render(verts, None, pred.cameras, self.decoder.settings(self.size))
        a = alpha[0].cpu().numpy()
        if not (a > 0.5).any():
            return None
        x1, y1, x2, y2 = mask_bbox(a)
        p1, p2 = crop.to_original(np.array([x1, y1])), crop.to_original(np.array([x2, y2]))
        return np.array([p1[0], p1[1], p2[0], p2[1]])

    def predict(self, image: np.ndarray, mask: np.ndarray | None = None, box=None, recrop: int = 2,
                refine_steps: int = 0, hypotheses: int = 4, progress: bool = False) -> ImagePrediction:
        """Predict one instance.

        Args:
            image: (H, W, 3) RGB in [0, 1] (e.g. :func:`fitter.inputs.collection.read_image`).
            mask: (H, W) object mask in {0, 1}, or None.
            box: (x1, y1, x2, y2) object box in pixels when there is no mask (default: the whole image).
            recrop: without a mask, how many times to re-crop around the last prediction's silhouette and predict
                again (stops early when the window no longer moves).
            refine_steps: test-time optimisation passes after the prediction (0: none).
            hypotheses: camera hypotheses the refinement starts from.
        Returns:
            :class:`ImagePrediction`
        """

        image = np.asarray(image, dtype=np.float32)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) RGB image, got {image.shape}")
        H, W = image.shape[:2]
        t0 = time.perf_counter()
        if mask is not None:
            mask = np.asarray(mask, dtype=np.float32)
            if mask.shape != (H, W):
                raise ValueError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the image is {W}x{H}")
            if not (mask > 0.5).any():
                raise ValueError("mask is empty")
            crop = self.crop_for_mask(mask)
        elif box is not None:
            crop = square_crop(np.asarray(box, dtype=np.float64), padding=self.train_config.padding, size=self.size)
        else:
            crop = whole_image_crop((H, W), self.size)
        pred = self.predict_crops(self.crop_tensor(image, crop, mask))
        for _ in range(int(recrop) if mask is None else 0):
            b = self._silhouette_box(pred, crop)
            if b is None:
                break
            new = square_crop(b, padding=self.train_config.padding, size=self.size)
            moved = max(abs(new.x0 - crop.x0), abs(new.y0 - crop.y0), abs(new.side - crop.side)) / crop.side
            crop = new
            pred = self.predict_crops(self.crop_tensor(image, crop))
            if moved < 0.02:
                break
        camera = self.pixel_camera(pred, crop)
        verts, uv = self.decode(pred)
        verts_np, uv_np = verts[0].cpu().numpy(), uv[0].permute(1, 2, 0).cpu().numpy()
        faces = self.decoder.template.faces
        steps = 0
        if refine_steps > 0:
            target = mask if mask is not None else \
                (render_silhouette(verts_np, faces, camera, (H, W)) > 0.5).astype(np.float32)
            if target.any():
                camera, verts_np, uv_np = self._refine(image, target, camera, pred, refine_steps, hypotheses, progress)
                steps = int(refine_steps)
        silhouette = render_silhouette(verts_np, faces, camera, (H, W))
        return ImagePrediction(camera=camera, crop=crop, verts=verts_np, faces=np.asarray(faces), uv=uv_np,
                               silhouette=silhouette, mask_given=mask is not None, codes=pred.detach(),
                               seconds=time.perf_counter() - t0, refined_steps=steps)

    def _refine(self, image, mask, camera, pred, steps, hypotheses, progress):
        # weak perspective, as the networks are: a photo's focal length is not the RUN's collection's
        cfg = dataclasses.replace(self.fit_config, focal=None)
        img, msk, dt, crop = prepare_sample(image, mask, size=cfg.size, padding=cfg.padding)
        data = PreparedBatch(ids=["image"], images=torch.from_numpy(img).permute(2, 0, 1)[None],
                             masks=torch.from_numpy(msk)[None], dts=torch.from_numpy(dt)[None], crops=[crop])
        inst = InstanceState(coef=pred.coef.cpu(), residual=pred.residual.cpu(), tex_code=pred.tex_code.cpu())
        fitter, state = refine_instances(self.decoder.template, self.decoder.model, data, cfg, [camera], inst,
                                         Refinement(rounds=int(steps), passes=1, hypotheses=hypotheses),
                                         device=self.device, progress=progress)

        best = int(state.multiplex.best()[0])
        cam = pixel_cameras(state, fitter.data.crops)[0][best]
        verts, uv = instance_meshes(fitter.template, state)
        baked = fitter.baked_textures(state) if cfg.bake_steps > 0 else None   # the photo's own colours (fitter.bake)
        if baked is not None:
            uv = baked[0]
        return cam, verts[0].cpu().numpy(), uv[0].permute(1, 2, 0).cpu().numpy()

    # ------------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def time_inference(self, n: int = 30, threads: int | None = 2, decode: bool = True) -> dict:
        """Median and mean milliseconds per image of batch-1 inference on random crops.

        Args:
            n: timed repetitions (after 3 warm-up passes).
            threads: ``torch.set_num_threads`` during the measurement (restored after); None keeps the current.
            decode: include decoding the mesh and UV texture (otherwise the network pass only).
        """
        old = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(int(threads))
        try:
            x = torch.rand(1, 3, self.size, self.size, device=self.device)
            times = []
            for i in range(n + 3):
                t0 = time.perf_counter()
                p = self.predict_crops(x)
                if decode:
                    self.decode(p)
                if i >= 3:
                    times.append(1000.0 * (time.perf_counter() - t0))
        finally:
            torch.set_num_threads(old)
        return {"ms_median": float(np.median(times)), "ms_mean": float(np.mean(times)), "n": n,
                "threads": threads if threads is not None else old, "size": self.size, "decode": decode}


def predict_file(image_path: str | Path, run_dir: str | Path, mask_path: str | Path | None = None,
                 out_dir: str | Path | None = None, refine_steps: int = 0, weights: str | Path | None = None,
                 device="cpu", view_size: int = 256, box=None) -> dict:
    """``scripts/predict.py``: predict one photo and write the results.

    Writes into ``out_dir`` (default ``<image stem>_pred`` beside the image): ``mesh.obj`` (+ ``mesh.mtl``,
    ``mesh.png`` texture; template frame), ``camera.json`` (original-image pixel camera), ``predicted_view.png``,
    ``overlay.png``, ``novel_90.png``, ``novel_180.png``, ``silhouette.png`` (the predicted object mask in the
    original image) and ``prediction.json`` (summary). ``box`` (x1, y1, x2, y2) frames the object when there is no mask
    (the network was trained on object-centred crops; the whole image is the fallback).

    Raises:
        ValueError / fitter.inputs.collection.CollectionError naming the file for unreadable inputs or a missing model.
    """

    image_path = Path(image_path)
    image = read_image(image_path)
    mask = None
    if mask_path is not None:
        mask = read_mask(mask_path)
        if mask.shape != image.shape[:2]:
            raise ValueError(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]} but {image_path} is "
                             f"{image.shape[1]}x{image.shape[0]}")
        if not mask.any():
            raise ValueError(f"{mask_path}: mask is empty")
    out = Path(out_dir) if out_dir is not None else image_path.with_name(image_path.stem + "_pred")
    out.mkdir(parents=True, exist_ok=True)
    predictor = Predictor.load(run_dir, weights=weights, device=device)
    p = predictor.predict(image, mask, box=box, refine_steps=refine_steps)
    tmpl = predictor.decoder.template
    # written in the template file's frame, as a fit RUN's outputs (fitter.results.outputs)
    frame = predictor.fit_config.template_frame
    camera = camera_to_file(p.camera, frame).to_json()
    save_obj(out / "mesh.obj", frame.points_to_file(p.verts), p.faces, texture=p.uv, sphere=tmpl.sphere)
    atomic.write_json(out / "camera.json", camera, indent=1)
    crop_img = crop_image(image, CropTransform(p.crop.x0, p.crop.y0, p.crop.side, view_size), fill=1.0)
    views = render_prediction_views(predictor.decoder, p.verts, p.uv, p.camera, p.crop, crop_img, view_size)
    for name, img in views.items():
        save_png(out / f"{name}.png", img)
    save_png(out / "silhouette.png", p.silhouette)
    summary = {"image": str(image_path), "mask": None if mask_path is None else str(mask_path),
               "mask_given": p.mask_given, "camera": camera, "frame": frame.to_json(), "seconds": round(p.seconds, 4),
               "refined_steps": p.refined_steps, "files": sorted(x.name for x in out.iterdir())}
    atomic.write_json(out / "prediction.json", summary, indent=1)
    return summary
