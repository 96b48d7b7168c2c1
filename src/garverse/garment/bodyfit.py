"""The rest-pose body a garment is built on or transferred to, with its measurements."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from garverse.core.body import BodyParams
from garverse.garment.measure import BodyMeasurements, measure_body


@dataclass(frozen=True)
class BodyContext:
    """A body in its rest pose, as numpy (world frame, metres).

    Attributes:
        phenotypes: (6,) anny phenotypes.
        vertices_rest: (V, 3) float64; faces: (F, 3) int64; joints_rest: (J, 3) float64.
        skin_weights: (V, J) float64 dense LBS weights; bone_labels: J names.
        measurements: heights, sections and limb axes of this body.
    """

    phenotypes: np.ndarray
    vertices_rest: np.ndarray
    faces: np.ndarray
    joints_rest: np.ndarray
    skin_weights: np.ndarray
    bone_labels: tuple[str, ...]
    measurements: BodyMeasurements


def body_context(phenotypes: np.ndarray, dtype: torch.dtype = torch.float32) -> BodyContext:
    """The rest body of ``phenotypes`` (6,), evaluated by anny in ``dtype`` (float32 as the dataset;
    float64 for the template build, whose result must not depend on the machine)."""
    from garverse.body.anny_body import get_body

    body = get_body(dtype)
    params = body.default_params(1)
    params = BodyParams(torch.as_tensor(np.asarray(phenotypes), dtype=dtype).reshape(1, -1),
                        params.pose_rotvec, params.translation)
    with torch.no_grad():
        state = body.forward(params)
    v = state.vertices_rest[0].double().numpy()
    j = state.joints_rest[0].double().numpy()
    w = body.skin_weights.double().numpy()
    m = measure_body(v, j, body.bone_labels, w)
    return BodyContext(np.asarray(phenotypes, dtype=np.float64), v, body.faces, j, w, tuple(body.bone_labels), m)


@functools.lru_cache(maxsize=2)
def mean_body_context(dtype: torch.dtype = torch.float32) -> BodyContext:
    """The mean anny body (all phenotypes 0.5): the body every template and style garment wears."""
    return body_context(np.full(6, 0.5), dtype)
