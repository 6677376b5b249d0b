"""Checkpoint files that cannot be misread: checksummed, fingerprinted, written atomically.

The fitter's ``RUN/checkpoint.pt`` and the amortisation's ``OUT/checkpoint.pt`` share this container::

    b"CMFIT-CHECKPOINT\\n"               magic
    8 bytes, little-endian               length of the header
    header (UTF-8 JSON)                  {"version", "kind", "sha256", "size", "fingerprint"}
    payload                              torch.save of the state dict, ``size`` bytes

Everything is checked before the payload is unpickled: the magic (a random or foreign file), the lengths (a
truncated file), the SHA-256 of the payload (a flipped byte, which torch's own format loads silently most of
the time) and the fingerprint (what the state depends on: template content, instance ids, settings). A mismatch
of the fingerprint names the entries that differ, so a user knows which option or file changed.
"""
from __future__ import annotations

import hashlib
import io
import json
import struct
from pathlib import Path

import torch

from deformable.atomic import atomic_write

__all__ = ["CheckpointError", "write_checkpoint", "read_checkpoint", "sha256_file", "sha256_text"]

MAGIC = b"CMFIT-CHECKPOINT\n"
VERSION = 1
_MAX_HEADER = 1 << 24  # a header is a few kB; anything larger is a corrupt length field


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and why."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_checkpoint(path: str | Path, payload: dict, fingerprint: dict, kind: str) -> None:
    """Atomically write ``payload`` (anything torch.save takes) with its checksum and ``fingerprint`` (JSON)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    header = json.dumps({"version": VERSION, "kind": kind, "sha256": hashlib.sha256(data).hexdigest(),
                         "size": len(data), "fingerprint": fingerprint}, sort_keys=True).encode("utf-8")

    def write(f):
        f.write(MAGIC)
        f.write(struct.pack("<Q", len(header)))
        f.write(header)
        f.write(data)

    atomic_write(path, write)


def _describe(value) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def read_checkpoint(path: str | Path, kind: str, fingerprint: dict | None = None, map_location="cpu",
                    ignore: tuple[str, ...] = (), defaults: dict | None = None) -> tuple[dict, dict]:
    """The payload and fingerprint of a checkpoint written by :func:`write_checkpoint`.

    Args:
        kind: what the caller expects ("fit", "amortize"); another kind is refused.
        fingerprint: when given, every key of it must equal the stored one (keys in ``ignore`` excepted).
        defaults: the value of a key the stored fingerprint lacks (a setting added to cmfit after the checkpoint
            was written had its default then).
    Raises:
        CheckpointError naming the file: missing, a folder, empty, truncated, not a cmfit checkpoint, a checksum
        mismatch, another kind, or a fingerprint mismatch (listing the entries that differ).
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file; remove it or fit into another --out")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({e.strerror or e})") from None
    advice = "remove it (or resume into another --out) and fit again"
    if not raw:
        raise CheckpointError(f"{path}: checkpoint is empty (0 bytes; a write was cut short?); {advice}")
    if not raw.startswith(MAGIC):
        if raw[:2] == b"PK":  # torch's zip format: a checkpoint of an older cmfit, which had no checksum
            raise CheckpointError(f"{path}: checkpoint of an older cmfit without a checksum, so it cannot be "
                                  f"verified; {advice}")
        raise CheckpointError(f"{path}: not a cmfit checkpoint (unknown or corrupt contents); {advice}")
    off = len(MAGIC)
    if len(raw) < off + 8:
        raise CheckpointError(f"{path}: checkpoint is truncated ({len(raw)} bytes); {advice}")
    (n,) = struct.unpack("<Q", raw[off:off + 8])
    if n > _MAX_HEADER or len(raw) < off + 8 + n:
        raise CheckpointError(f"{path}: checkpoint is truncated or corrupt (header of {n} bytes in a "
                              f"{len(raw)}-byte file); {advice}")
    try:
        header = json.loads(raw[off + 8:off + 8 + n].decode("utf-8"))
        size, digest = int(header["size"]), str(header["sha256"])
    except (ValueError, KeyError, TypeError):
        raise CheckpointError(f"{path}: checkpoint header is corrupt; {advice}") from None
    data = raw[off + 8 + n:]
    if len(data) != size:
        raise CheckpointError(f"{path}: checkpoint is truncated or has trailing bytes ({len(data)} payload bytes, "
                              f"{size} expected); {advice}")
    if hashlib.sha256(data).hexdigest() != digest:
        raise CheckpointError(f"{path}: checkpoint fails its checksum (the file is corrupt); {advice}")
    if header.get("kind") != kind:
        raise CheckpointError(f"{path}: a {header.get('kind')!r} checkpoint, not a {kind!r} one")
    saved = header.get("fingerprint") or {}
    if defaults:
        saved = {**{k: v for k, v in defaults.items() if k in (fingerprint or {})}, **saved}
    if fingerprint is not None:
        diff = sorted(k for k in set(fingerprint) | set(saved)
                      if k not in ignore and json.dumps(saved.get(k), sort_keys=True)
                      != json.dumps(fingerprint.get(k), sort_keys=True))
        if diff:
            what = "; ".join(f"{k}: checkpoint {_describe(saved.get(k))}, now {_describe(fingerprint.get(k))}"
                             for k in diff[:6])
            more = f" (and {len(diff) - 6} more)" if len(diff) > 6 else ""
            raise CheckpointError(f"{path}: checkpoint was made with other settings or inputs ({what}{more}); "
                                  "resume with the same inputs and options, or write to another --out")
    try:
        payload = torch.load(io.BytesIO(data), map_location=map_location, weights_only=False)
    except Exception as e:  # the checksum matched, so this is a payload cmfit itself wrote wrongly
        raise CheckpointError(f"{path}: checkpoint payload cannot be loaded ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: checkpoint payload is a {type(payload).__name__}, not a state dict")
    return payload, saved
