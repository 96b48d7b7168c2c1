"""Shared test setup: one thread per process (2-core machines oversubscribe badly), fixed seeds,
tolerances named once, and the body model loaded once per test session."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

#: Tolerances, named once (float32 skinning / geometry round-off).
ATOL_F32 = 1e-5
ATOL_F64 = 1e-10


@pytest.fixture(scope="session")
def body():
    """The anny body adapter (loads from the anny cache; ``python -m garverse.body.cache`` builds it)."""
    from garverse.body.anny_body import get_body

    return get_body()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
