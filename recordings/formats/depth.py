"""Decode depth images from ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` messages.

Depth stays in the units the camera wrote: ``uint16`` counts (16UC1, mono16; metres = counts times the
depth scale) or ``float32`` metres (32FC1). Zero (and NaN for float) means "no measurement".
"""

from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np
from PIL import Image as PILImage

from cellscan.recordings.formats.errors import RecordingContentError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
DEPTH_ENCODINGS: dict[str, np.dtype[Any]] = {
    "16UC1": np.dtype("<u2"),
    "mono16": np.dtype("<u2"),
    "32FC1": np.dtype("<f4"),
}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# compressed_depth_image_transport's ConfigHeader: int32 format (upstream writes 0, INV_DEPTH, also
# for 16-bit frames), then float32 depthQuantA and depthQuantB.
CONFIG_HEADER = struct.Struct("<iff")


def default_depth_scale(encoding: str) -> float:
    """Metres per depth unit for an encoding when the recording does not say (realsense-ros: mm)."""
    return 1.0 if encoding.startswith("32FC1") else 0.001


def decode_depth(msg: Any, msgtype: str, where: str) -> tuple[np.ndarray, str]:
    """Decode one depth message.

    Args:
        msg: A rosbags ``Image`` or ``CompressedImage``.
        msgtype: Its type name.
        where: ``file: topic`` for error messages.

    Returns:
        The (height, width) array (uint16 or float32, native byte order) and the source encoding.

    Raises:
        RecordingContentError: Unknown encoding, or data that does not match the declared size.
    """
    if msgtype == IMAGE:
        return _decode_image(msg, where), str(msg.encoding)
    if msgtype == COMPRESSED_IMAGE:
        return _decode_compressed(msg, where)
    raise RecordingContentError(f"{where}: message type {msgtype}; expected {IMAGE} or {COMPRESSED_IMAGE}")


def _decode_image(msg: Any, where: str) -> np.ndarray:
    encoding = str(msg.encoding)
    if encoding not in DEPTH_ENCODINGS:
        raise RecordingContentError(
            f"{where}: unknown depth encoding {encoding!r}; expected one of {', '.join(DEPTH_ENCODINGS)}"
        )
    dtype: np.dtype[Any] = DEPTH_ENCODINGS[encoding]
    if msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data: np.ndarray[Any, np.dtype[np.uint8]] = np.asarray(msg.data, dtype=np.uint8)
    if step < width * dtype.itemsize or data.size < step * height or height * width == 0:
        raise RecordingContentError(
            f"{where}: image data of {data.size} bytes does not hold {width}x{height} {encoding} "
            f"with step {step}"
        )
    rows = data[: step * height].reshape(height, step)[:, : int(width * dtype.itemsize)]
    return np.ascontiguousarray(rows).view(dtype).reshape(height, width).astype(dtype.newbyteorder("="))


def _decode_compressed(msg: Any, where: str) -> tuple[np.ndarray, str]:
    fmt = str(msg.format)
    encoding = fmt.split(";", maxsplit=1)[0].strip()
    if "compressedDepth" not in fmt:
        raise RecordingContentError(
            f"{where}: CompressedImage format {fmt!r}; expected a compressedDepth depth image"
        )
    if "rvl" in fmt.lower():
        raise RecordingContentError(f"{where}: compressedDepth RVL is not supported; expected PNG")
    data = bytes(msg.data)
    start = data.find(PNG_SIGNATURE, 0, 64)
    if start < 0:
        raise RecordingContentError(f"{where}: compressedDepth data holds no PNG image")
    try:
        with PILImage.open(io.BytesIO(data[start:])) as png:
            values = np.array(png)
    except Exception as exc:
        raise RecordingContentError(f"{where}: corrupt PNG in compressedDepth data ({exc})") from exc
    if encoding in ("16UC1", "mono16"):
        return values.astype(np.uint16), encoding
    if encoding == "32FC1" and start >= CONFIG_HEADER.size:
        _, quant_a, quant_b = CONFIG_HEADER.unpack_from(data, 0)
        inv = values.astype(np.float32)
        with np.errstate(divide="ignore"):
            depth = np.where(inv > 0, quant_a / (inv - quant_b), np.nan).astype(np.float32)
        return depth, encoding
    raise RecordingContentError(
        f"{where}: compressedDepth of encoding {encoding!r}; expected 16UC1, mono16 or 32FC1"
    )


def valid_pixels(depth: np.ndarray) -> int:
    """Count the pixels that hold a measurement (non-zero, finite)."""
    if depth.dtype.kind == "f":
        return int(np.count_nonzero(np.isfinite(depth) & (depth > 0)))
    return int(np.count_nonzero(depth))
