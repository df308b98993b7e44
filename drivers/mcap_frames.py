"""Camera frames in rowpilot's MCAP recordings (the ``/camera/depth`` channel).

Frames are stored as Foxglove ``foxglove.RawImage`` messages in JSON:
``encoding`` ``16UC1`` (OAK-D raw subpixel disparity or depth in mm, told
apart by ``rowpilot_unit``) or ``32FC1``, the pixels base64-encoded and
little-endian, so a recording replays bit for bit.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from drivers.samples import DepthFrame, DepthUnit

TOPIC = "/camera/depth"
ENCODINGS = {DepthUnit.DISPARITY_SUBPX8: "16UC1", DepthUnit.DEPTH_MM: "16UC1",
             DepthUnit.DISPARITY_PX: "32FC1", DepthUnit.DEPTH_M: "32FC1"}
DTYPES: dict[str, Any] = {"16UC1": np.dtype("<u2"), "32FC1": np.dtype("<f4")}


def frame_message(frame: DepthFrame, frame_id: str = "camera_left") -> dict[str, Any]:
    """A RawImage JSON message for ``frame`` (timestamp: capture time, or reception)."""
    enc = ENCODINGS[frame.unit]
    data = np.ascontiguousarray(frame.data, dtype=DTYPES[enc])
    t = frame.t_capture_ns if frame.t_capture_ns is not None else frame.t_rx_ns
    h, w = data.shape
    return {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
            "frame_id": frame_id, "width": w, "height": h, "encoding": enc,
            "step": w * data.itemsize, "data": base64.b64encode(data.tobytes()).decode("ascii"),
            "rowpilot_unit": frame.unit.value, "rowpilot_seq": frame.seq,
            "rowpilot_t_rx_ns": frame.t_rx_ns, "rowpilot_t_capture_ns": frame.t_capture_ns}


def frame_from_message(msg: dict[str, Any]) -> DepthFrame:
    """The DepthFrame a RawImage message holds (bit for bit)."""
    enc = msg["encoding"]
    raw = np.frombuffer(base64.b64decode(msg["data"]), dtype=DTYPES[enc])
    native = np.uint16 if enc == "16UC1" else np.float32
    arr = raw.reshape(int(msg["height"]), int(msg["width"])).astype(native)
    return DepthFrame(data=arr, unit=DepthUnit(msg["rowpilot_unit"]),
                      t_rx_ns=int(msg["rowpilot_t_rx_ns"]), seq=int(msg["rowpilot_seq"]),
                      t_capture_ns=msg.get("rowpilot_t_capture_ns"))


def read_camera_frames(path: Path) -> Iterator[tuple[float, DepthUnit, Any]]:
    """(time in s, unit, pixels) of every frame recorded in ``path``."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, _, message in reader.iter_messages(topics=[TOPIC]):
            fr = frame_from_message(json.loads(message.data))
            t = fr.t_capture_ns if fr.t_capture_ns is not None else fr.t_rx_ns
            yield t / 1e9, fr.unit, fr.data
