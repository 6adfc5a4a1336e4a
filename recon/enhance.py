"""The images SfM reads: the keyframes at SfM's working size (recon.worksize), with contrast enhancement by
CLAHE (Pizer et al. 1987, as in the source paper) on the luminance channel, colours kept.

Colour images are converted to LAB (8-bit) or YCrCb (8- and 16-bit) and CLAHE runs on L / Y only;
grey images are equalised directly. The originals are never touched: enhanced copies go to the
caller's output directory under the same image name (frames.image_name), each written under a
temporary name and renamed. A manifest in the output directory records the settings and the images
done, so a rerun with the same settings skips them (resumable) and a rerun with other settings redoes
everything. Images are BGR(A) / grey numpy arrays as OpenCV reads them.

With `max_side_px` set, an image larger than that is decoded at the working size (recon.worksize) and
enhanced there; `clahe=False` writes plain copies at the working size (an image already small enough is
hard-linked, not re-encoded), for SfM without enhancement on photos larger than its working size.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from aerial_common.config import spec, to_dict
from aerial_common.errors import InputFileError
from aerial_common.run.atomic import atomic_write_bytes, atomic_write_text
from aerial_common.run.frames import FrameRecord, image_name
from recon.worksize import needs_resize, read_image, working_size

MANIFEST = "enhance_manifest.json"


@dataclass(frozen=True)
class EnhanceConfig:
    enabled: bool = spec(True, doc="false: SfM reads the originals")
    clip_limit: float = spec(2.0, lo=0.1, hi=40.0, doc="CLAHE contrast limit (histogram clip, x mean bin)")
    tile_grid: int = spec(8, lo=1, hi=64, doc="tiles per image side")
    colour_space: Literal["lab", "ycrcb"] = spec("lab", doc="luminance channel: LAB L or YCrCb Y")
    jpeg_quality: int = spec(95, lo=50, hi=100, doc="when the image name ends in .jpg/.jpeg")
    num_threads: int = spec(2, lo=1, hi=256)


@dataclass(frozen=True)
class EnhanceReport:
    out_dir: Path
    written: list[str]  # image names written this run
    skipped: list[str]  # already enhanced with the same settings

    def summary(self) -> dict[str, int]:
        return {"written": len(self.written), "skipped": len(self.skipped)}


def enhance_image(image: np.ndarray, cfg: EnhanceConfig) -> np.ndarray:
    """CLAHE on the luminance of a grey, BGR or BGRA image (uint8 or uint16); same shape and dtype."""
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"CLAHE needs uint8 or uint16 images, got {img.dtype}")
    clahe = cv2.createCLAHE(clipLimit=cfg.clip_limit, tileGridSize=(cfg.tile_grid, cfg.tile_grid))
    if img.ndim == 2:
        return clahe.apply(img)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"expected a grey, BGR or BGRA image, got shape {img.shape}")
    bgr, alpha = (img[..., :3], img[..., 3:]) if img.shape[2] == 4 else (img, None)
    # OpenCV's LAB conversion is 8-bit (or float) only; 16-bit images go through YCrCb.
    if cfg.colour_space == "lab" and img.dtype == np.uint8:
        fwd, inv = cv2.COLOR_BGR2LAB, cv2.COLOR_LAB2BGR
    else:
        fwd, inv = cv2.COLOR_BGR2YCrCb, cv2.COLOR_YCrCb2BGR
    conv = cv2.cvtColor(np.ascontiguousarray(bgr), fwd)
    conv[..., 0] = clahe.apply(np.ascontiguousarray(conv[..., 0]))
    out = cv2.cvtColor(conv, inv)
    return out if alpha is None else np.concatenate([out, alpha], axis=2)


def _settings(cfg: EnhanceConfig, max_side_px: int, clahe: bool) -> dict:
    d = to_dict(cfg)
    for key in ("enabled", "num_threads"):
        d.pop(key)
    return {**d, "max_side_px": max_side_px, "clahe": clahe}


def _read_manifest(path: Path, settings: dict) -> set[str]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, ValueError):
        return set()
    if doc.get("settings") != settings:
        return set()
    return set(doc.get("done", []))


def _link(src: Path, dst: Path) -> None:
    """`dst` as a hard link to `src` (a copy across file systems), replacing what was there."""
    if not src.is_file():
        raise InputFileError(f"{src}: missing or not an image OpenCV can read")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _encode(name: str, image: np.ndarray, cfg: EnhanceConfig) -> bytes:
    ext = Path(name).suffix.lower() or ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise InputFileError(f"{name}: OpenCV cannot encode images of this type")
    return buf.tobytes()


def enhance_frames(
    frames: Sequence[FrameRecord],
    image_root: Path,
    out_dir: Path,
    cfg: EnhanceConfig,
    max_side_px: int = 0,
    clahe: bool = True,
) -> EnhanceReport:
    """Write CLAHE copies of the frames' images (`image_root / frame.image_path`) to
    `out_dir / image_name(frame)`, no larger than `max_side_px` on their long side (0: original size;
    `clahe` False: plain copies); images already written with the same settings are skipped."""
    image_root, out_dir = Path(image_root), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = out_dir / MANIFEST
    settings = _settings(cfg, max_side_px, clahe)
    done = _read_manifest(manifest, settings)
    if not done:
        # Other settings (or none recorded): forget the old list before writing anything new.
        atomic_write_text(manifest, json.dumps({"settings": settings, "done": []}) + "\n")
    todo, skipped = [], []
    for f in frames:
        name = image_name(f)
        if name in done and (out_dir / name).is_file():
            skipped.append(name)
        else:
            todo.append((f, name))

    def work(item: tuple[FrameRecord, str]) -> str:
        f, name = item
        src = Path(f.image_path) if Path(f.image_path).is_absolute() else image_root / f.image_path
        resize = needs_resize(f.width, f.height, max_side_px)
        if not clahe and not resize:
            _link(src, out_dir / name)
            return name
        img = read_image(src, working_size(f.width, f.height, max_side_px) if resize else None)
        atomic_write_bytes(out_dir / name, _encode(name, enhance_image(img, cfg) if clahe else img, cfg))
        return name

    written: list[str] = []
    with ThreadPoolExecutor(max_workers=cfg.num_threads) as pool:
        try:
            for name in pool.map(work, todo):
                written.append(name)
                done.add(name)
                # Recorded after each image so an interrupted run resumes where it stopped.
                atomic_write_text(manifest, json.dumps({"settings": settings, "done": sorted(done)}) + "\n")
        finally:
            pool.shutdown(cancel_futures=True)
    return EnhanceReport(out_dir, written, skipped)
