"""Collections: the single-view photos, masks and optional ground truth that every later stage reads.

Two layouts are read, detected automatically by :func:`load_collection`.

Folder layout (the one users make)::

    root/images/<id>.png|jpg|jpeg    photos (grayscale, RGBA and 16-bit files are converted)
    root/masks/<id>.png              object where > 127 (8-bit) or > half range (16-bit)
    root/template.obj|ply|off|glb    optional category template
    root/cameras.json                optional ground truth, {id: {"R": 3x3, "s": float, "t": [col, row]}}
    root/splits.json                 optional {"train": [ids], "test": [ids]}
    root/keypoints.json              optional {id: [[x, y, visible], ...]} in original-image pixels (fitter/inputs/keypoints.py)

CUB-200-2011 with the CMR / U-CMR annotations (docs/conventions.md#cub-layout)::

    root/images/<rel_path>                              the CUB images
    root/cachedir/cub/data/{split}_cub_cleaned.mat      struct array ``images``: rel_path, bbox, full-image mask,
                                                        optional parts (3 x 15 keypoints, fitter/inputs/keypoints.py)
    root/cachedir/cub/sfm/anno_{split}.mat              struct array ``sfm_anno``: rot, scale, trans (SfM cameras)

Cameras are :class:`deformable.cameras.PixelCamera` in continuous pixel coordinates of the original image (see
the conventions in ``deformable/cameras.py``). CMR's SfM translations are 1-based MATLAB pixel coordinates, where
pixel ``i`` (1-based) has its centre at ``i``; in our coordinates that centre is ``i - 0.5``, so ``t = trans - 0.5``.

Bad instances (an unreadable image, a missing or empty mask, a mask whose size differs from its image) are
skipped with a reason naming the file; the rest loads. Validation happens once at load time (full decoding
for small collections, header checks for big ones); anything that only shows up when the pixels are decoded
raises :class:`CollectionError` from :meth:`Collection.load`, which :func:`fitter.inputs.preprocess.prepare` reports
as a skip.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
import cv2
import numpy as np

from deformable import atomic
from deformable.cameras import PixelCamera, check_focal
from fitter.inputs.keypoints import cub_parts_to_keypoints, read_keypoints_json

__all__ = [
    "Sample",
    "Collection",
    "CollectionError",
    "load_collection",
    "read_image",
    "read_mask",
    "mask_grey_fraction",
    "to_rgb_float",
    "binarize_mask",
    "read_cameras_json",
    "write_cameras_json",
    "read_cub_sfm",
    "IMAGE_EXTENSIONS",
    "TEMPLATE_EXTENSIONS",
]

log = logging.getLogger(__name__)

# Preference order when one id has several files (images/a.png and images/a.jpg).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
TEMPLATE_EXTENSIONS = (".obj", ".ply", ".off", ".glb", ".gltf", ".stl")

# Up to this many instances, validation decodes every image and mask; above it, only headers are read
# (cheap) and decoding errors surface lazily from Collection.load.
FULL_CHECK_LIMIT = 500

# Tolerance for accepting a camera matrix as a rotation.
_ROTATION_TOL = 1e-3


class CollectionError(ValueError):
    """Bad collection data; the message names the file (and the id where there is one)."""


# ----------------------------------------------------------------------------------------------------------------
# Pixel decoding (pure functions on arrays, plus thin file readers)
# ----------------------------------------------------------------------------------------------------------------
def _dtype_max(a: np.ndarray) -> float:
    if a.dtype == np.uint8:
        return 255.0
    if a.dtype == np.uint16:
        return 65535.0
    if np.issubdtype(a.dtype, np.integer):
        return float(np.iinfo(a.dtype).max)
    return 1.0  # float images are taken to be in [0, 1]


def to_rgb_float(raw: np.ndarray, bgr: bool = True) -> np.ndarray:
    """Convert a decoded image of any common kind to float RGB in [0, 1].

    Grayscale is replicated, gray+alpha / RGBA are composited on white (the fill used outside crops), and 8-bit,
    16-bit and float data are scaled by their range.

    Args:
        raw: (H, W), (H, W, 1), (H, W, 2) gray+alpha, (H, W, 3) or (H, W, 4) colour(+alpha); uint8, uint16 or float.
        bgr: whether colour channels are in OpenCV's BGR order.
    Returns:
        (H, W, 3) float32 RGB in [0, 1].
    """
    a = np.asarray(raw)
    if a.dtype == bool:
        a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"unsupported image shape {tuple(np.shape(raw))}")
    x = a.astype(np.float32) / np.float32(_dtype_max(a))
    x = np.nan_to_num(x, nan=1.0, posinf=1.0, neginf=0.0)
    x = np.clip(x, 0.0, 1.0)
    c = x.shape[2]
    if c in (2, 4):
        alpha = x[:, :, c - 1 : c]
        colour = x[:, :, : c - 1]
        x = colour * alpha + (1.0 - alpha)
        c -= 1
    if c == 1:
        x = np.repeat(x, 3, axis=2)
    elif bgr:
        x = x[:, :, ::-1]
    return np.ascontiguousarray(x, dtype=np.float32)


def binarize_mask(raw: np.ndarray) -> np.ndarray:
    """Object indicator of a decoded mask.

    Object where the value exceeds half the range: > 127 for 8-bit, > 32767 for 16-bit, > 0.5 for float and
    0/1 integer masks (MATLAB logicals). Colour masks use the maximum over the colour channels; an alpha channel
    is used instead when the colour channels are constant (a cut-out saved as RGBA).

    Args:
        raw: (H, W) or (H, W, C) mask, bool / uint8 / uint16 / float.
    Returns:
        (H, W) float32 in {0, 1}.
    """
    a = np.asarray(raw)
    if a.ndim == 3:
        if a.shape[2] == 1:
            a = a[:, :, 0]
        elif a.shape[2] in (2, 4):
            colour, alpha = a[:, :, :-1], a[:, :, -1]
            a = alpha if np.ptp(colour) == 0 and np.ptp(alpha) > 0 else colour.max(axis=2)
        else:
            a = a.max(axis=2)
    if a.ndim != 2:
        raise ValueError(f"unsupported mask shape {tuple(np.shape(raw))}")
    if a.dtype == bool:
        return a.astype(np.float32)
    if np.issubdtype(a.dtype, np.integer):
        if a.size and a.max() <= 1:
            return (a > 0).astype(np.float32)  # 0/1 label masks
        return (a > math.floor(0.5 * _dtype_max(a))).astype(np.float32)  # > 127 for uint8, > 32767 for uint16
    return (np.nan_to_num(a.astype(np.float64), nan=0.0) > 0.5).astype(np.float32)


def _read_bytes(path: Path) -> np.ndarray:
    if not path.is_file():
        raise CollectionError(f"{path}: file not found")
    try:
        buf = np.fromfile(str(path), dtype=np.uint8)
    except OSError as e:
        raise CollectionError(f"{path}: cannot read file ({e.strerror or e})") from None
    if buf.size == 0:
        raise CollectionError(f"{path}: file is empty")
    return buf


def _is_jpeg(buf: np.ndarray) -> bool:
    return buf.size >= 2 and buf[0] == 0xFF and buf[1] == 0xD8


def _decode(path: Path, gray: bool) -> np.ndarray:
    buf = _read_bytes(path)
    # JPEGs are decoded with EXIF orientation applied (what viewers show and what masks are drawn on);
    # everything else unchanged so alpha and 16-bit survive.
    if _is_jpeg(buf):
        flags = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
    else:
        flags = cv2.IMREAD_UNCHANGED
    raw = cv2.imdecode(buf, flags)
    if raw is None:
        raise CollectionError(f"{path}: cannot decode image (corrupt or unsupported format)")
    return raw


def read_image(path: str | Path) -> np.ndarray:
    """Read a photo as (H, W, 3) float32 RGB in [0, 1] (see :func:`to_rgb_float`).

    Raises:
        CollectionError naming the file when it cannot be read or decoded.
    """
    return _read_decoded(path, False, lambda raw: to_rgb_float(raw, bgr=True))


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask file as (H, W) float32 in {0, 1} (see :func:`binarize_mask`).

    Raises:
        CollectionError naming the file when it cannot be read or decoded.
    """
    return _read_decoded(path, True, binarize_mask)


def _read_decoded(path: str | Path, gray: bool, convert) -> np.ndarray:
    """``convert`` of the decoded file, its ValueError (an unusable array) reported as a CollectionError naming it."""
    path = Path(path)
    raw = _decode(path, gray=gray)
    try:
        return convert(raw)
    except ValueError as e:
        raise CollectionError(f"{path}: {e}") from None


def mask_grey_fraction(path: str | Path) -> float:
    """Fraction of a mask file's pixels that are neither near black nor near white (10 to 90 % of the range).

    A drawn or rendered mask has grey only along its anti-aliased outline; a photo saved as a mask is mostly
    grey, which :func:`binarize_mask` would hide by thresholding it into a plausible-looking blob.

    Raises:
        CollectionError naming the file when it cannot be read or decoded.
    """
    path = Path(path)
    a = np.asarray(_decode(path, gray=True))
    if a.ndim == 3:
        a = a[:, :, :-1].max(axis=2) if a.shape[2] in (2, 4) else a.max(axis=2)
    if a.size == 0 or a.dtype == bool or (np.issubdtype(a.dtype, np.integer) and a.max() <= 1):
        return 0.0
    x = a.astype(np.float64) / _dtype_max(a)
    return float(np.mean((x > 0.1) & (x < 0.9)))


def _header_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file from its header only (EXIF orientation applied for JPEGs)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            if im.format == "JPEG":
                orientation = im.getexif().get(0x0112, 1)
                if orientation in (5, 6, 7, 8):
                    w, h = h, w
            return int(w), int(h)
    except FileNotFoundError:
        raise CollectionError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise CollectionError(f"{path}: cannot read image header ({e})") from None


# ----------------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------------
def _checked_camera(d: object, where: str) -> PixelCamera:
    if not isinstance(d, dict) or not {"R", "s", "t"} <= set(d):
        raise CollectionError(f"{where}: expected {{'R': 3x3, 's': float, 't': [x, y]}}, got {d!r:.200}")
    try:
        R = np.asarray(d["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(d["t"], dtype=np.float64).reshape(2)
        s = float(np.asarray(d["s"], dtype=np.float64).reshape(()))
    except (TypeError, ValueError) as e:
        raise CollectionError(f"{where}: malformed camera ({e})") from None
    if not (np.all(np.isfinite(R)) and np.isfinite(s) and np.all(np.isfinite(t))):
        raise CollectionError(f"{where}: camera has non-finite (NaN/inf) entries")
    if not s > 0:
        raise CollectionError(f"{where}: camera scale s must be positive, got {s}")
    err = np.abs(R @ R.T - np.eye(3)).max()
    det = np.linalg.det(R)
    if err > _ROTATION_TOL or det < 0:
        raise CollectionError(f"{where}: R is not a rotation (|R R^T - I| = {err:.2g}, det = {det:.3f})")
    focal = d.get("focal")
    if focal is not None:
        try:
            focal = check_focal(float(focal))
        except (TypeError, ValueError):
            raise CollectionError(f"{where}: focal must be a positive number of pixels, got {d['focal']!r:.50}") from None
    return PixelCamera(R, s, t, focal)


def read_cameras_json(path: str | Path) -> dict[str, PixelCamera]:
    """Read a ``cameras.json``: ``{id: {"R": 3x3, "s": float, "t": [col, row]}}`` (pixel cameras of the originals).

    Raises:
        CollectionError naming the file (and the id) for unreadable JSON, a malformed entry, NaN/inf values,
        a non-positive scale or a matrix that is not a rotation.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise CollectionError(f"{path}: cannot read ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise CollectionError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(data, dict):
        raise CollectionError(f"{path}: expected an object mapping id -> camera, got {type(data).__name__}")
    return {str(k): _checked_camera(v, f"{path}: id '{k}'") for k, v in data.items()}


def write_cameras_json(path: str | Path, cams: dict[str, PixelCamera]) -> None:
    """Write cameras in the ``cameras.json`` schema (ids sorted).

    Raises:
        ValueError naming the id before anything is written, if a camera has non-finite entries.
    """
    out = {}
    for k in sorted(cams):
        c = cams[k]
        if not (np.all(np.isfinite(c.R)) and np.isfinite(c.s) and np.all(np.isfinite(c.t))):
            raise ValueError(f"camera '{k}' has non-finite entries; not writing {path}")
        out[str(k)] = c.to_json()
    atomic.write_json(path, out, indent=1)


def _loadmat(path: Path) -> dict:
    import scipy.io

    try:
        return scipy.io.loadmat(str(path), struct_as_record=False, squeeze_me=True)
    except FileNotFoundError:
        raise CollectionError(f"{path}: file not found") from None
    except Exception as e:  # scipy raises a zoo of types (MatReadError, ValueError, OSError) for bad files
        raise CollectionError(f"{path}: cannot read MATLAB file ({type(e).__name__}: {e})") from None


def _struct_array(mat: dict, name: str, path: Path) -> np.ndarray:
    if name not in mat:
        raise CollectionError(f"{path}: no variable '{name}' (found {sorted(k for k in mat if not k.startswith('__'))})")
    # squeeze_me turns a 1-element struct array into a bare struct
    return np.atleast_1d(np.asarray(mat[name], dtype=object))


def read_cub_sfm(path: str | Path) -> list[PixelCamera]:
    """Read CMR's SfM cameras (``sfm/anno_{split}.mat``, variable ``sfm_anno``) as pixel cameras.

    CMR stores ``x = scale * (rot @ X)[:2] + trans`` in 1-based MATLAB pixels; the returned cameras use
    ``t = trans - 0.5`` (our continuous coordinates, pixel centres at ``j + 0.5``).

    Returns:
        One camera per entry, in file order (aligned 1:1 with ``images`` of ``{split}_cub_cleaned.mat``).
    Raises:
        CollectionError naming the file and the entry index for a missing field or a bad camera.
    """
    path = Path(path)
    anno = _struct_array(_loadmat(path), "sfm_anno", path)
    cams = []
    for i, a in enumerate(anno):
        try:
            d = {"R": a.rot, "s": a.scale, "t": np.asarray(a.trans, dtype=np.float64).reshape(2) - 0.5}
        except (AttributeError, ValueError, TypeError) as e:
            raise CollectionError(f"{path}: sfm_anno[{i}] lacks rot/scale/trans ({e})") from None
        cams.append(_checked_camera(d, f"{path}: sfm_anno[{i}]"))
    return cams


# ----------------------------------------------------------------------------------------------------------------
# The collection
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Sample:
    """One instance, decoded.

    Attributes:
        id: instance id (file stem).
        image: (H, W, 3) float32 RGB in [0, 1].
        mask: (H, W) float32 in {0, 1}.
    """

    id: str
    image: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class _PackedMask:
    """A binary mask stored as bits (CUB keeps thousands of full-image masks in memory)."""

    shape: tuple[int, int]
    bits: np.ndarray

    @staticmethod
    def pack(mask: np.ndarray) -> "_PackedMask":
        return _PackedMask(tuple(mask.shape), np.packbits(mask.astype(bool), axis=None))

    def unpack(self) -> np.ndarray:
        n = self.shape[0] * self.shape[1]
        return np.unpackbits(self.bits, count=n).reshape(self.shape).astype(np.float32)


@dataclass
class Collection:
    """The usable instances of a collection and its optional ground truth.

    Attributes:
        root: the collection folder.
        ids: usable instance ids, sorted.
        image_paths: id -> image file.
        mask_paths: id -> mask file (CUB: the ``{split}_cub_cleaned.mat`` holding the mask).
        template_path: ``root/template.*`` if present.
        cameras: id -> ground-truth pixel camera of the original image (folder: cameras.json; CUB: SfM).
        splits: split name -> ids (usable ones only), from splits.json or CUB's split files; empty if none.
        skipped: (file or id, reason) for every instance that could not be used.
        layout: "folder" or "cub".
        bboxes: id -> annotated box (x1, y1, x2, y2) in continuous pixel coordinates (CUB only).
        keypoints: id -> (P, 3) annotated keypoints ``(x, y, visible)`` in continuous pixel coordinates of the
            original image, the same P for every id (folder: keypoints.json; CUB: ``parts``); empty if none.
        warnings: problems that did not stop the load (``ground_truth="warn"``: an unusable cameras.json).
    """

    root: Path
    ids: list[str]
    image_paths: dict[str, Path]
    mask_paths: dict[str, Path]
    template_path: Path | None
    cameras: dict[str, PixelCamera]
    splits: dict[str, list[str]]
    skipped: list[tuple[str, str]]
    layout: str
    bboxes: dict[str, np.ndarray] = field(default_factory=dict)
    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    _masks: dict[str, _PackedMask] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, split: str | None) -> list[str]:
        """Ids of a split: "train", "test", ... from the split files; None or "all" gives every id.

        Raises:
            CollectionError listing the available splits for an unknown one.
        """
        if split is None or split == "all":
            return list(self.ids)
        if split not in self.splits:
            avail = ", ".join(["all"] + sorted(self.splits))
            where = "splits.json" if self.layout == "folder" else "*_cub_cleaned.mat"
            raise CollectionError(f"{self.root}: unknown split '{split}' (available: {avail}; splits come from {where})")
        return list(self.splits[split])

    def load(self, id: str) -> Sample:
        """Decode one instance.

        Raises:
            CollectionError naming the file for an unknown id, an unreadable image or mask, an empty mask or
            a mask whose size differs from its image.
        """
        if id not in self.image_paths:
            raise CollectionError(f"{self.root}: unknown id '{id}'")
        ipath = self.image_paths[id]
        image = read_image(ipath)
        if id in self._masks:
            mask = self._masks[id].unpack()
        elif id in self.mask_paths:
            mask = read_mask(self.mask_paths[id])
        else:
            raise CollectionError(f"{ipath}: no mask for id '{id}'")
        mpath = self.mask_paths.get(id, ipath)
        if mask.shape != image.shape[:2]:
            raise CollectionError(
                f"{mpath}: mask size {mask.shape[1]}x{mask.shape[0]} differs from image {ipath} "
                f"({image.shape[1]}x{image.shape[0]})"
            )
        if not mask.any():
            raise CollectionError(f"{mpath}: mask of '{id}' is empty")
        return Sample(id=id, image=image, mask=mask)


def _skip(skipped: list[tuple[str, str]], what: str | Path, reason: str) -> None:
    skipped.append((str(what), reason))
    log.warning("skipping %s: %s", what, reason)


def _find_template(root: Path) -> Path | None:
    found = [root / f"template{ext}" for ext in TEMPLATE_EXTENSIONS if (root / f"template{ext}").is_file()]
    if len(found) > 1:
        log.info("%s: several templates %s; using %s", root, [p.name for p in found], found[0].name)
    return found[0] if found else None


def _files_by_stem(folder: Path, skipped: list[tuple[str, str]], kind: str) -> dict[str, Path]:
    """stem -> file for the image files in a folder, reporting unsupported files and duplicated stems."""
    by_stem: dict[str, list[Path]] = {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.is_dir():
            continue
        if p.suffix.lower() not in IMAGE_EXTENSIONS:
            _skip(skipped, p, f"not a supported {kind} file (expected {', '.join(IMAGE_EXTENSIONS)})")
            continue
        by_stem.setdefault(p.stem, []).append(p)
    out = {}
    for stem, paths in by_stem.items():
        paths.sort(key=lambda p: IMAGE_EXTENSIONS.index(p.suffix.lower()))
        out[stem] = paths[0]
        for p in paths[1:]:
            _skip(skipped, p, f"duplicate {kind} for id '{stem}'; using {paths[0].name}")
    return out


def _check_pair(ipath: Path, mask_src: Path | np.ndarray, full: bool, mask_name: str = "mask") -> str | None:
    """Why an (image, mask) pair is unusable, or None. mask_src: a mask file or an in-memory (H, W) mask."""
    try:
        if full:
            h, w = read_image(ipath).shape[:2]
        else:
            w, h = _header_size(ipath)
        if isinstance(mask_src, np.ndarray):
            mask, mname = mask_src, mask_name
        elif full:
            mask, mname = read_mask(mask_src), f"mask {mask_src}"
        else:
            mw, mh = _header_size(mask_src)
            mask, mname = None, f"mask {mask_src}"
            if (mw, mh) != (w, h):
                return f"{mname} is {mw}x{mh} but image {ipath} is {w}x{h}"
        if mask is not None:
            if mask.shape != (h, w):
                return f"{mname} is {mask.shape[1]}x{mask.shape[0]} but image {ipath} is {w}x{h}"
            if not mask.any():
                return f"{mname} is empty (no object pixels)"
    except CollectionError as e:
        return str(e)
    return None


def _read_splits(path: Path, usable: set[str]) -> dict[str, list[str]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CollectionError(f"{path}: cannot read splits ({e})") from None
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise CollectionError(f'{path}: expected {{"train": [ids], "test": [ids]}}')
    splits = {}
    for name, ids in data.items():
        ids = [str(i) for i in ids]
        missing = [i for i in ids if i not in usable]
        if missing:
            log.warning("%s: split '%s' lists %d ids that are not usable (skipped or absent), e.g. %s",
                        path, name, len(missing), missing[:5])
        splits[str(name)] = sorted(i for i in dict.fromkeys(ids) if i in usable)
    return splits


def _load_folder(root: Path, split_hint: str | None, validate: bool, full_check: bool | None,
                 ground_truth: str = "strict") -> Collection:
    img_dir, mask_dir = root / "images", root / "masks"
    skipped: list[tuple[str, str]] = []
    images = _files_by_stem(img_dir, skipped, "image")
    masks = _files_by_stem(mask_dir, skipped, "mask") if mask_dir.is_dir() else {}

    restrict: set[str] | None = None
    splits_path = root / "splits.json"
    if split_hint not in (None, "all"):
        if not splits_path.is_file():
            raise CollectionError(f"{root}: split '{split_hint}' requested but there is no splits.json")
        wanted = _read_splits(splits_path, set(images))
        if split_hint not in wanted:
            raise CollectionError(f"{splits_path}: unknown split '{split_hint}' (available: {', '.join(sorted(wanted))})")
        restrict = set(wanted[split_hint])

    for stem in sorted(set(masks) - set(images)):
        _skip(skipped, masks[stem], "mask without an image")
    candidates = [i for i in sorted(images) if restrict is None or i in restrict]
    if full_check is None:
        full_check = len(candidates) <= FULL_CHECK_LIMIT
    ids = []
    for i in candidates:
        if i not in masks:
            hint = "" if mask_dir.is_dir() else " (no masks/ folder; scripts/make_masks.py makes masks)"
            _skip(skipped, images[i], f"missing mask {mask_dir / (i + '.png')}{hint}")
            continue
        if validate:
            why = _check_pair(images[i], masks[i], full_check)
            if why is not None:
                _skip(skipped, images[i], why)
                continue
        ids.append(i)
    if not ids:
        raise CollectionError(
            f"{root}: no usable instances ({len(images)} images, {len(masks)} masks; "
            f"{len(skipped)} skipped{': ' + skipped[0][1] if skipped else ''})"
        )
    usable = set(ids)
    splits = _read_splits(splits_path, usable) if splits_path.is_file() else {}
    if restrict is not None:
        splits = {split_hint: splits.get(split_hint, [])}
    cameras, keypoints, warnings = {}, {}, []
    cam_path = root / "cameras.json"
    kp_path = root / "keypoints.json"
    try:
        if cam_path.is_file():
            cameras = {k: v for k, v in read_cameras_json(cam_path).items() if k in usable}
        keypoints = read_keypoints_json(kp_path, usable) if kp_path.is_file() else {}
    except CollectionError as e:
        # ground truth only serves evaluation: a fit can go on without it
        if ground_truth != "warn":
            raise
        cameras, keypoints = {}, {}
        warnings.append(f"{e}; no evaluation against ground truth")
        log.warning("%s", warnings[-1])
    return Collection(
        root=root, ids=ids, image_paths={i: images[i] for i in ids}, mask_paths={i: masks[i] for i in ids},
        template_path=_find_template(root), cameras=cameras, splits=splits, skipped=skipped, layout="folder",
        keypoints=keypoints, warnings=warnings,
    )


def _cub_bbox(rec: object) -> np.ndarray | None:
    """CUB's 1-based inclusive (x1, y1, x2, y2) box as continuous coordinates (x1 - 1, y1 - 1, x2, y2)."""
    try:
        b = rec.bbox
        return np.array([float(b.x1) - 1.0, float(b.y1) - 1.0, float(b.x2), float(b.y2)])
    except (AttributeError, TypeError, ValueError):
        return None


def _cub_parts(rec: object, where: str) -> np.ndarray | None:
    """A record's ``parts`` as (P, 3) keypoints (fitter/inputs/keypoints.py), or None (absent or malformed: warned)."""
    parts = getattr(rec, "parts", None)
    if parts is None:
        return None
    try:
        return cub_parts_to_keypoints(parts)
    except (TypeError, ValueError) as e:
        log.warning("%s: unusable parts (%s); no keypoints for this instance", where, e)
        return None


def _consistent_keypoints(keypoints: dict[str, np.ndarray], where: Path) -> dict[str, np.ndarray]:
    """Keep the instances with the most common keypoint count (warning about the others)."""
    if not keypoints:
        return keypoints
    P = int(np.bincount([len(a) for a in keypoints.values()]).argmax())
    odd = sorted(k for k, a in keypoints.items() if len(a) != P)
    if odd:
        log.warning("%s: %d instances have parts with another count than %d, e.g. %s; no keypoints for them",
                    where, len(odd), P, odd[:5])
    return {k: a for k, a in keypoints.items() if len(a) == P}


def _cub_dirs(root: Path) -> tuple[Path, Path]:
    return root / "cachedir" / "cub" / "data", root / "cachedir" / "cub" / "sfm"


def _is_cub(root: Path) -> bool:
    data_dir, _ = _cub_dirs(root)
    return data_dir.is_dir() and any(data_dir.glob("*_cub_cleaned.mat"))


def _load_cub(root: Path, split_hint: str | None, validate: bool, full_check: bool | None) -> Collection:
    data_dir, sfm_dir = _cub_dirs(root)
    suffix = "_cub_cleaned.mat"
    files = {p.name[: -len(suffix)]: p for p in sorted(data_dir.glob("*" + suffix))}
    if split_hint not in (None, "all"):
        if split_hint not in files:
            raise CollectionError(f"{data_dir}: no {split_hint}{suffix} (available splits: {', '.join(sorted(files))})")
        files = {split_hint: files[split_hint]}

    skipped: list[tuple[str, str]] = []
    image_paths: dict[str, Path] = {}
    mask_paths: dict[str, Path] = {}
    packed: dict[str, _PackedMask] = {}
    bboxes: dict[str, np.ndarray] = {}
    cameras: dict[str, PixelCamera] = {}
    keypoints: dict[str, np.ndarray] = {}
    splits: dict[str, list[str]] = {}
    for split, mat_path in files.items():
        recs = _struct_array(_loadmat(mat_path), "images", mat_path)
        cams: list[PixelCamera] | None = None
        sfm_path = sfm_dir / f"anno_{split}.mat"
        if sfm_path.is_file():
            cams = read_cub_sfm(sfm_path)
            if len(cams) != len(recs):
                log.warning("%s has %d cameras but %s has %d instances; not using its cameras",
                            sfm_path, len(cams), mat_path, len(recs))
                cams = None
        check_full = full_check if full_check is not None else len(recs) <= FULL_CHECK_LIMIT
        split_ids = []
        for k, rec in enumerate(recs):
            where = f"{mat_path}: images[{k}]"
            try:
                rel = str(rec.rel_path)
                mask = binarize_mask(np.asarray(rec.mask))
            except (AttributeError, ValueError) as e:
                _skip(skipped, where, f"lacks a usable rel_path / mask ({e})")
                continue
            iid = Path(rel).stem
            if iid in image_paths:
                _skip(skipped, where, f"duplicate id '{iid}' (already in another entry)")
                continue
            ipath = root / "images" / rel
            if validate:
                why = _check_pair(ipath, mask, check_full, f"mask of {where}")
                if why is not None:
                    _skip(skipped, iid, why)
                    continue
            image_paths[iid], mask_paths[iid] = ipath, mat_path
            packed[iid] = _PackedMask.pack(mask > 0.5)
            bb = _cub_bbox(rec)
            if bb is not None:
                bboxes[iid] = bb
            if cams is not None:
                cameras[iid] = cams[k]
            kp = _cub_parts(rec, where)
            if kp is not None:
                keypoints[iid] = kp
            split_ids.append(iid)
        splits[split] = sorted(split_ids)
    ids = sorted(image_paths)
    if not ids:
        raise CollectionError(
            f"{root}: no usable CUB instances in {', '.join(str(p) for p in files.values())} "
            f"({len(skipped)} skipped{': ' + skipped[0][1] if skipped else ''})"
        )
    return Collection(
        root=root, ids=ids, image_paths=image_paths, mask_paths=mask_paths, template_path=_find_template(root),
        cameras=cameras, splits=splits, skipped=skipped, layout="cub", bboxes=bboxes,
        keypoints=_consistent_keypoints(keypoints, data_dir), _masks=packed,
    )


def load_collection(
    path: str | Path,
    *,
    split_hint: str | None = None,
    validate: bool = True,
    full_check: bool | None = None,
    ground_truth: str = "strict",
) -> Collection:
    """Open a collection, detecting its layout (CUB if ``cachedir/cub/data/*_cub_cleaned.mat`` exists, else folder).

    Args:
        path: the collection root.
        split_hint: only load this split ("train", "test", ...; None / "all" loads everything). For CUB this
            reads only that split's .mat files.
        validate: check every instance now and skip the bad ones (recorded in ``skipped``, logged).
        full_check: decode every image and mask while validating (True), read headers only (False), or decide
            by size (None: full up to ``FULL_CHECK_LIMIT`` instances).
        ground_truth: "strict" (a malformed cameras.json or keypoints.json raises) or "warn" (it is logged, kept
            in ``warnings`` and the collection loads without ground truth: what a fit wants, which only evaluates
            with it).
    Returns:
        The :class:`Collection`.
    Raises:
        CollectionError when the folder is not a collection, nothing usable remains, or cameras.json /
        splits.json / the .mat files are malformed (naming the file and id).
    """
    root = Path(path).expanduser()
    if not root.is_dir():
        raise CollectionError(f"{root}: not a folder")
    if _is_cub(root):
        return _load_cub(root, split_hint, validate, full_check)
    if ground_truth not in ("strict", "warn"):
        raise ValueError(f"ground_truth must be 'strict' or 'warn', got {ground_truth!r}")
    if (root / "images").is_dir():
        return _load_folder(root, split_hint, validate, full_check, ground_truth)
    raise CollectionError(
        f"{root}: not a collection (expected images/ and masks/, or the CUB layout with "
        f"cachedir/cub/data/*_cub_cleaned.mat)"
    )

