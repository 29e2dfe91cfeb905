from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np
import pytest
from PIL import Image as PILImage
from rosbags.typesys import Stores, get_typestore

from cellscan.recordings.formats.depth import COMPRESSED_IMAGE, IMAGE, decode_depth, valid_pixels
from cellscan.recordings.formats.errors import RecordingContentError

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def header() -> Any:
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="cam")


def image(array: np.ndarray, encoding: str, *, bigendian: bool = False, pad: int = 0) -> Any:
    h, w = array.shape
    rows = array.astype(array.dtype.newbyteorder(">" if bigendian else "<")).view(np.uint8).reshape(h, -1)
    rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
    return T["sensor_msgs/msg/Image"](
        header=header(),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=rows.shape[1],
        data=rows.ravel(),
    )


def compressed(array: np.ndarray, fmt: str, quant: tuple[float, float] = (0.0, 0.0), kind: int = 1) -> Any:
    buf = io.BytesIO()
    PILImage.fromarray(array).save(buf, format="PNG")
    data = struct.pack("<iff", kind, *quant) + buf.getvalue()
    return T["sensor_msgs/msg/CompressedImage"](
        header=header(), format=fmt, data=np.frombuffer(data, np.uint8)
    )


@pytest.mark.parametrize("encoding", ["16UC1", "mono16"])
@pytest.mark.parametrize("bigendian", [False, True])
def test_uint16_images_decode_bit_exact(encoding: str, bigendian: bool) -> None:
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    out, enc = decode_depth(image(depth, encoding, bigendian=bigendian, pad=6), IMAGE, "f: /d")
    assert enc == encoding and out.dtype == np.uint16
    np.testing.assert_array_equal(out, depth)


def test_float_images_decode() -> None:
    depth = np.array([[0.3, np.nan], [0.0, 0.45]], dtype=np.float32)
    out, _ = decode_depth(image(depth, "32FC1"), IMAGE, "f: /d")
    np.testing.assert_array_equal(out, depth)
    assert valid_pixels(out) == 2


def test_compressed_depth_png_16bit() -> None:
    depth = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 37).astype(np.uint16)
    out, enc = decode_depth(compressed(depth, "16UC1; compressedDepth png"), COMPRESSED_IMAGE, "f: /d")
    assert enc == "16UC1"
    np.testing.assert_array_equal(out, depth)


def test_compressed_depth_32bit_inverse_quantisation() -> None:
    quant_a, quant_b = 100.0 * 101.0, 1.0 - 100.0 * 101.0 / 10.0
    truth = np.array([[0.3, 0.4], [0.5, 0.0]], dtype=np.float32)
    inv = np.where(truth > 0, quant_a / np.where(truth > 0, truth, 1) + quant_b, 0).round().astype(np.uint16)
    out, enc = decode_depth(
        compressed(inv, "32FC1; compressedDepth png", (quant_a, quant_b), 0), COMPRESSED_IMAGE, "x"
    )
    assert enc == "32FC1"
    np.testing.assert_allclose(out[:1], truth[:1], rtol=1e-3)
    assert np.isnan(out[1, 1])


def test_unknown_encoding_names_topic_and_expectation() -> None:
    msg = image(np.zeros((2, 2), np.uint16), "rgb8")
    with pytest.raises(
        RecordingContentError,
        match=r"^f: /d: unknown depth encoding 'rgb8'; expected one of 16UC1, mono16, 32FC1$",
    ):
        decode_depth(msg, IMAGE, "f: /d")


def test_short_data_is_an_error() -> None:
    msg = image(np.zeros((2, 2), np.uint16), "16UC1")
    msg.data = msg.data[:5]
    with pytest.raises(RecordingContentError, match=r"image data of 5 bytes does not hold 2x2 16UC1"):
        decode_depth(msg, IMAGE, "f: /d")


def test_compressed_colour_is_not_depth() -> None:
    msg = compressed(np.zeros((2, 2), np.uint16), "jpeg")
    with pytest.raises(RecordingContentError, match=r"format 'jpeg'; expected a compressedDepth depth image"):
        decode_depth(msg, COMPRESSED_IMAGE, "f: /d")


def test_corrupt_png_is_an_error() -> None:
    data = struct.pack("<iff", 1, 0, 0) + b"\x89PNG\r\n\x1a\n" + b"garbage"
    msg = T["sensor_msgs/msg/CompressedImage"](
        header=header(), format="16UC1; compressedDepth", data=np.frombuffer(data, np.uint8)
    )
    with pytest.raises(RecordingContentError, match=r"corrupt PNG in compressedDepth data"):
        decode_depth(msg, COMPRESSED_IMAGE, "f: /d")
