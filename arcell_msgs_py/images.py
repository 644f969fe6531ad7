"""sensor_msgs/Image and CameraInfo conversions (numpy arrays <-> messages, no cv_bridge)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

# encoding -> (dtype, channels)
_ENCODINGS = {
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "mono8": (np.uint8, 1),
    "mono16": (np.uint16, 1),
    "16UC1": (np.uint16, 1),
    "32SC1": (np.int32, 1),
    "32FC1": (np.float32, 1),
}


def image_to_msg(img: np.ndarray, encoding: str, header: Header) -> Image:
    """img : (h, w) or (h, w, c) array matching ``encoding``."""
    if encoding not in _ENCODINGS:
        raise ValueError(f"unsupported encoding {encoding!r}; one of {sorted(_ENCODINGS)}")
    dtype, ch = _ENCODINGS[encoding]
    arr = np.ascontiguousarray(img, dtype=dtype)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] != ch:
        raise ValueError(f"{encoding} needs {ch} channel(s), got shape {img.shape}")
    h, w, _ = arr.shape
    msg = Image(header=header, height=h, width=w, encoding=encoding, is_bigendian=0)
    msg.step = w * ch * arr.itemsize
    msg.data = arr.tobytes()
    return msg


def image_from_msg(msg: Image) -> np.ndarray:
    """(h, w, c) array, or (h, w) for one channel; ValueError on an unknown encoding or bad size."""
    if msg.encoding not in _ENCODINGS:
        raise ValueError(f"unsupported encoding {msg.encoding!r}")
    dtype, ch = _ENCODINGS[msg.encoding]
    itemsize = np.dtype(dtype).itemsize
    row = msg.width * ch * itemsize
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise ValueError(
            f"image data {len(msg.data)} B too short for {msg.width}x{msg.height} {msg.encoding} step {msg.step}"
        )
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)[:, :row]
    arr = np.ascontiguousarray(buf).view(dtype)
    if msg.is_bigendian and itemsize > 1:
        arr = arr.byteswap()
    arr = arr.reshape(msg.height, msg.width, ch)
    return arr[:, :, 0] if ch == 1 else arr


COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8")


def rgb_from_msg(msg: Image, min_size: int = 1) -> np.ndarray:
    """(h, w, 3) uint8 RGB of an rgb8 / bgr8 / rgba8 image; ValueError naming the problem otherwise."""
    if msg.encoding not in COLOUR_ENCODINGS:
        raise ValueError(f"encoding {msg.encoding!r} is not one of {COLOUR_ENCODINGS}")
    if msg.width < min_size or msg.height < min_size:
        raise ValueError(f"image {msg.width}x{msg.height} is smaller than {min_size} px")
    img = image_from_msg(msg)
    if msg.encoding == "bgr8":
        img = img[:, :, ::-1]
    elif msg.encoding == "rgba8":
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: width, height in px; fx, fy, cx, cy in px; distortion (plumb_bob, 5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def camera_info_to_msg(intr: Intrinsics, header: Header) -> CameraInfo:
    K = intr.K
    P = np.zeros((3, 4))
    P[:3, :3] = K
    return CameraInfo(
        header=header,
        width=intr.width,
        height=intr.height,
        distortion_model="plumb_bob",
        d=[float(v) for v in intr.distortion],
        k=[float(v) for v in K.ravel()],
        r=[float(v) for v in np.eye(3).ravel()],
        p=[float(v) for v in P.ravel()],
    )


def camera_info_from_msg(msg: CameraInfo) -> Intrinsics:
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError("CameraInfo has no focal length")
    return Intrinsics(
        int(msg.width), int(msg.height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
        tuple(float(v) for v in msg.d),
    )
