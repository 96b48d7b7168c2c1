"""Body-part features for the garment parser from MediaPipe's pose landmark network (BlazePose GHUM
"full", the network ``vision.roi_pose`` already runs on every person), read as a frozen encoder.

Why: the parser is trained from scratch on 814 labelled photos (``train.parser``); no pretrained
segmentation weights can be downloaded here. The pose network, trained by its authors on far more
people than that, ships inside the ``mediapipe`` package we depend on; its decoder knows where the
torso, arms, legs, waist and feet are, which is most of what separates a skirt from trousers, a dress
from a top over a skirt, footwear from trouser hems. The parser (``vision.parser.GarmentParser`` with
``ParserConfig.pose_features``) adds these maps, projected by learned 1x1 convolutions, to its own
encoder stages; the pose network itself is never trained. No library gives a network's intermediate
tensors, so they are read with the LiteRT interpreter's ``experimental_preserve_all_tensors``
(tested: identical with and without the XNNPACK delegate).

The network sees a **square** 256 x 256 crop of the person (as MediaPipe frames a person); the
parser's portrait crop is that square's central columns (:func:`square_frame`), so the parser crops
the maps the same way (``GarmentParser``). Inputs: RGB in [0, 1].

Maps (:data:`POSE_MAPS`, by the model's tensor names; checked at load):

| key | shape | what |
|---|---|---|
| ``s4`` | 88 x 64 x 64 | decoder features before the landmark heat-map head (48), the 39 heat-map logits, the person-segmentation logit (average-pooled from 256 px) |
| ``s8`` | 48 x 32 x 32 | decoder features at stride 8 |
| ``s16`` | 48 x 16 x 16 | decoder features at stride 16 |
"""

from __future__ import annotations

import functools
import threading
from typing import Sequence

import numpy as np

#: Input side of the pose network (pixels).
POSE_INPUT_SIZE = 256
#: The tensors read, by name: key -> (tensor names, their (H, W, C) shapes). Names are those of
#: ``pose_landmark_full.tflite`` in mediapipe 0.10.21 (pinned).
POSE_TENSORS: dict[str, tuple[tuple[str, tuple[int, int, int]], ...]] = {
    "s4": (("model_1/model/add_11/add", (64, 64, 48)), ("Identity_3", (64, 64, 39)),
           ("Identity_2", (256, 256, 1))),
    "s8": (("model_1/model/add_10/add", (32, 32, 48)),),
    "s16": (("model_1/model/add_9/add", (16, 16, 48)),),
}
#: Channels and side (cells across the square) of each map: its tensors' channels together, at the
#: side of the first (a larger one is average-pooled to it, :func:`pose_maps`).
POSE_MAPS: dict[str, tuple[int, int]] = {k: (sum(shape[2] for _, shape in ts), ts[0][1][0])
                                         for k, ts in POSE_TENSORS.items()}
#: Stride of each map relative to the parser's input (the square is the parser's height): the
#: encoder stage it joins (``vision.parser.GarmentParser``).
POSE_MAP_STRIDE: dict[str, int] = {"s4": 4, "s8": 8, "s16": 16}

_lock = threading.Lock()


class PoseFeatureError(RuntimeError):
    """The pose network or its tensors are missing (another mediapipe version)."""


@functools.lru_cache(maxsize=1)
def _feature_interpreter():
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:  # pragma: no cover - a project requirement
        raise PoseFeatureError("the parser's pose features need the LiteRT interpreter: pip install ai-edge-litert") from e
    import warnings

    from garverse.vision.roi_pose import landmark_model_path

    path = landmark_model_path()
    if not path.is_file():
        raise PoseFeatureError(f"MediaPipe's pose landmark network is missing: {path}")
    with warnings.catch_warnings():  # "intended for debugging": we read tensors, we do not modify them
        warnings.simplefilter("ignore")
        it = Interpreter(model_path=str(path), num_threads=1, experimental_preserve_all_tensors=True)
    it.allocate_tensors()
    by_name = {d["name"]: d for d in it.get_tensor_details()}
    index: dict[str, list[int]] = {}
    for key, tensors in POSE_TENSORS.items():
        index[key] = []
        for name, shape in tensors:
            d = by_name.get(name)
            if d is None or tuple(d["shape"][1:]) != shape:
                raise PoseFeatureError(f"{path}: no tensor {name!r} of shape {shape} (mediapipe 0.10.21 expected)")
            index[key].append(int(d["index"]))
    return it, int(it.get_input_details()[0]["index"]), index


def square_frame(frame: Sequence[float]) -> tuple[float, float, float, float]:
    """The square (x0, y0, x1, y1) about a portrait ``frame``'s centre, as tall as it."""
    x0, y0, x1, y1 = map(float, frame)
    if x1 - x0 > y1 - y0 + 1e-6:
        raise ValueError("pose features need a portrait (or square) frame")
    cx, half = (x0 + x1) / 2.0, (y1 - y0) / 2.0
    return cx - half, y0, cx + half, y1


def central_columns(height: int, width: int, stride: int = 1) -> slice:
    """The columns, at ``stride``, of a ``height`` x ``height`` square that a portrait ``width``
    wide about the same centre covers (the parser's crop of the pose network's square)."""
    off = (height - width) // 2 // stride
    return slice(off, off + width // stride)


def pose_maps(square_rgb: np.ndarray) -> dict[str, np.ndarray]:
    """The maps (:data:`POSE_MAPS`, each (C, n, n) float32) of a square uint8 RGB crop of a person."""
    import cv2

    if square_rgb.ndim != 3 or square_rgb.shape[2] != 3 or square_rgb.shape[0] != square_rgb.shape[1]:
        raise ValueError(f"expected a square (n, n, 3) RGB crop, got shape {square_rgb.shape}")
    n = square_rgb.shape[0]
    x = square_rgb if n == POSE_INPUT_SIZE else cv2.resize(
        square_rgb, (POSE_INPUT_SIZE, POSE_INPUT_SIZE),
        interpolation=cv2.INTER_AREA if n > POSE_INPUT_SIZE else cv2.INTER_LINEAR)
    x = (x.astype(np.float32) / 255.0)[None]
    it, inp, index = _feature_interpreter()
    out = {}
    with _lock:  # one interpreter, not re-entrant
        it.set_tensor(inp, x)
        it.invoke()
        for key, idxs in index.items():
            side = POSE_MAPS[key][1]
            parts = []
            for i in idxs:
                a = it.get_tensor(i)[0]
                if a.shape[0] != side:  # the 256 px segmentation logit: mean over 4 x 4 cells
                    f = a.shape[0] // side
                    a = a.reshape(side, f, side, f, a.shape[2]).mean((1, 3))
                parts.append(a)
            out[key] = np.ascontiguousarray(np.concatenate(parts, axis=2).transpose(2, 0, 1), dtype=np.float32)
    return out
