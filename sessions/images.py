"""Fluoroscopy frames on disk: TIFF (8/16-bit, multi-page) and PNG/JPEG, read and written here only."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import tifffile

from .atomic import atomic_write_bytes

__all__ = ["ImageFileError", "read_image", "read_image_stack", "write_image", "image_info", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".bmp")


class ImageFileError(ValueError):
    """An image that cannot be read; the message names the file and the problem."""


def _to_gray(path, array: np.ndarray) -> np.ndarray:
    if array.ndim == 3 and array.shape[2] in (3, 4):
        # Fluoroscopy stored as RGB(A): all channels equal in practice; average the colour ones.
        array = array[..., :3].mean(axis=2).astype(array.dtype)
    if array.ndim != 2:
        raise ImageFileError(f"{path}: expected a 2-D grey image, got an array of shape {array.shape}")
    if array.size == 0:
        raise ImageFileError(f"{path}: the image is empty")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ImageFileError(f"{path}: the image holds NaN or infinite values")
    return array


def read_image_stack(path) -> np.ndarray:
    """All frames of an image file as (K, H, W); a single-frame file gives K = 1."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"{path}: image file not found")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        try:
            with tifffile.TiffFile(path) as tif:
                pages = [_to_gray(path, page.asarray()) for page in tif.pages]
        except ImageFileError:
            raise
        except Exception as exc:  # tifffile raises many types for truncated/corrupt data
            raise ImageFileError(f"{path}: unreadable or truncated TIFF ({type(exc).__name__}: {exc})") from None
        if not pages:
            raise ImageFileError(f"{path}: the TIFF holds no image")
        if len({p.shape for p in pages}) != 1:
            raise ImageFileError(f"{path}: the TIFF's pages differ in size: {sorted({p.shape for p in pages})}")
        return np.stack(pages)
    if suffix in IMAGE_SUFFIXES:
        data = np.fromfile(path, dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if image is None:
            raise ImageFileError(f"{path}: unreadable or truncated {suffix[1:].upper()} image")
        if image.ndim == 3:
            image = image[..., [2, 1, 0, 3][: image.shape[2]]] if image.shape[2] in (3, 4) else image
        return _to_gray(path, image)[None]
    raise ImageFileError(f"{path}: unsupported image type {suffix!r} (expected one of {', '.join(IMAGE_SUFFIXES)})")


def read_image(path) -> np.ndarray:
    """One grey frame (H, W), keeping its dtype (uint8, uint16 or float)."""
    stack = read_image_stack(path)
    if len(stack) != 1:
        raise ImageFileError(f"{Path(path)}: holds {len(stack)} frames; read it with read_image_stack")
    return stack[0]


def write_image(path, image: np.ndarray) -> Path:
    """Write a grey (H, W) or colour (H, W, 3) uint8/uint16 image; the suffix picks TIFF or PNG/JPEG.

    Written atomically (temporary file, then rename) so a killed process never leaves half a frame.
    """
    path = Path(path)
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: write uint8 or uint16 images, got {image.dtype}")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        buf = io.BytesIO()
        tifffile.imwrite(buf, image, photometric="minisblack" if image.ndim == 2 else "rgb")
        data = buf.getvalue()
    elif suffix in (".png", ".jpg", ".jpeg", ".bmp"):
        out = image[..., ::-1] if image.ndim == 3 else image  # RGB -> OpenCV's BGR
        ok, encoded = cv2.imencode(suffix, out)
        if not ok:
            raise ValueError(f"{path}: OpenCV could not encode the image")
        data = encoded.tobytes()
    else:
        raise ValueError(f"{path}: unsupported image type {suffix!r}")
    return atomic_write_bytes(path, data)


def image_info(path) -> dict:
    """What an image file holds, for ``fluorokin info``."""
    stack = read_image_stack(path)
    return {
        "format": Path(path).suffix.lower().lstrip("."),
        "frames": int(stack.shape[0]),
        "width": int(stack.shape[2]),
        "height": int(stack.shape[1]),
        "dtype": str(stack.dtype),
        "min": float(stack.min()),
        "max": float(stack.max()),
        "mean": float(stack.mean()),
    }
