"""Image messages to files: compressed bytes are checked and written unchanged, raw pixels become PNG."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from recon import mcap_reader as mr


@dataclass(frozen=True)
class StoredImage:
    stamp_ns: int
    rel_path: str
    width: int
    height: int
    frame_id: str


def _check_encoded(data: bytes, verify: bool) -> tuple[str, int, int]:
    """(extension, width, height) of JPEG / PNG bytes; raises ValueError when they do not decode."""
    try:
        im = Image.open(io.BytesIO(data))
        fmt, (w, h) = im.format, im.size
        if fmt not in ("JPEG", "PNG"):
            raise ValueError(f"{fmt} images are not supported (JPEG or PNG)")
        if verify:
            if fmt == "JPEG":
                im.draft("L", (max(1, w // 8), max(1, h // 8)))  # DCT scaling: checks the data, fast
            im.load()
    except UnidentifiedImageError:
        # Pillow's own message names the in-memory buffer object (`<_io.BytesIO object at 0x…>`).
        raise ValueError("not a JPEG or PNG image (unrecognised data)") from None
    except (OSError, SyntaxError) as exc:
        raise ValueError(str(exc) or type(exc).__name__) from None
    return (".jpg" if fmt == "JPEG" else ".png"), int(w), int(h)


_RAW_CHANNELS = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "8UC3": 3,
    "mono16": 1,
    "16UC1": 1,
}


def _raw_to_png(msg: mr.RawImageMsg) -> tuple[bytes, int, int]:
    ch = _RAW_CHANNELS.get(msg.encoding)
    if ch is None:
        raise ValueError(f"raw image encoding {msg.encoding!r} is not supported")
    dtype = (
        np.dtype(">u2" if msg.is_bigendian else "<u2")
        if msg.encoding in ("mono16", "16UC1")
        else np.dtype(np.uint8)
    )
    row = msg.width * ch * dtype.itemsize
    step = msg.step or row
    if step < row or len(msg.data) < step * msg.height:
        raise ValueError(f"raw image data too short for {msg.width}x{msg.height} {msg.encoding}")
    buf = np.frombuffer(msg.data, np.uint8, count=step * msg.height).reshape(msg.height, step)[:, :row]
    img = (
        np.ascontiguousarray(buf)
        .view(dtype)
        .reshape(msg.height, msg.width, ch)
        .astype(dtype.newbyteorder("="))
    )
    conv = {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGRA}.get(msg.encoding)
    img = cv2.cvtColor(img, conv) if conv is not None else img
    ok, png = cv2.imencode(".png", img if ch > 1 else img[:, :, 0])
    if not ok:
        raise ValueError("PNG encoding failed")
    return png.tobytes(), msg.width, msg.height


def store_image(msg: mr.ImageMsg | mr.RawImageMsg, out_dir: Path, stem: str, verify: bool) -> StoredImage:
    """Write the image under `out_dir/stem.<ext>`: compressed bytes unchanged, raw pixels as PNG.
    An undecodable image raises ValueError naming its stamp."""
    try:
        return _store(msg, out_dir, stem, verify)
    except ValueError as exc:
        s, ns = divmod(msg.stamp_ns, 1_000_000_000)
        raise ValueError(f"image stamped {s}.{ns:09d} s: {exc}") from None


def _store(msg: mr.ImageMsg | mr.RawImageMsg, out_dir: Path, stem: str, verify: bool) -> StoredImage:
    if isinstance(msg, mr.RawImageMsg):
        data, w, h = _raw_to_png(msg)
        ext = ".png"
    else:
        try:
            ext, w, h = _check_encoded(msg.data, verify)
            data = msg.data
        except ValueError:
            # Other formats (WebP, ...) OpenCV can read become PNG; anything else is undecodable.
            img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise
            ok, png = cv2.imencode(".png", img)
            if not ok:
                raise
            data, ext, (h, w) = png.tobytes(), ".png", img.shape[:2]
    rel = stem + ext
    path = out_dir / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)  # made durable by one sync before the directory is renamed into place
    return StoredImage(msg.stamp_ns, rel, int(w), int(h), msg.frame_id)
