"""Shared test setup: the thread policy (one thread unless OMP_NUM_THREADS says otherwise, so the
suite can be run with 1 and 2 threads), fixed seeds, tolerances and the shared-data location named
once, and the body model loaded once per test session."""

import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", os.environ["OMP_NUM_THREADS"])

import numpy as np
import pytest
import torch

from garverse.core.compute import configure_threads

configure_threads(int(os.environ["OMP_NUM_THREADS"]))

#: The workplace's shared folder (real photos with licences, CCP): beside the checkout, or
#: ``$GARVERSE_SHARED_DIR``. With ``GARVERSE_REQUIRE_SHARED=1`` (CI) a missing file fails the test
#: instead of skipping it.
SHARED_DIR = Path(os.environ.get("GARVERSE_SHARED_DIR") or Path(__file__).resolve().parents[2] / "shared")
REAL_DIR = SHARED_DIR / "data" / "real"
REQUIRE_SHARED = os.environ.get("GARVERSE_REQUIRE_SHARED") == "1"


def _missing_reason(path: Path) -> str:
    return f"shared data file {path} absent (set GARVERSE_SHARED_DIR to the folder holding data/real)"


def requires_real(*names: str):
    """Mark for tests that read real photos ``REAL_DIR/<name>``: skipped, with the path in the
    reason, when one is absent (failed instead under ``GARVERSE_REQUIRE_SHARED=1``)."""
    missing = [REAL_DIR / n for n in names if not (REAL_DIR / n).is_file()]
    if missing and REQUIRE_SHARED:
        raise FileNotFoundError(_missing_reason(missing[0]))
    return pytest.mark.skipif(bool(missing), reason=_missing_reason(missing[0]) if missing else "")


def real_photo(name: str) -> Path:
    """Path of a real photo, or skip (fail under ``GARVERSE_REQUIRE_SHARED=1``) with the reason."""
    path = REAL_DIR / name
    if not path.is_file():
        if REQUIRE_SHARED:
            pytest.fail(_missing_reason(path))
        pytest.skip(_missing_reason(path))
    return path

#: Tolerances, named once (float32 skinning / geometry round-off).
ATOL_F32 = 1e-5
ATOL_F64 = 1e-10


@pytest.fixture(scope="session")
def body():
    """The anny body adapter (loads from the anny cache; ``python -m garverse.body.cache`` builds it)."""
    from garverse.body.anny_body import get_body

    return get_body()


@pytest.fixture(scope="session")
def body64():
    """The anny body adapter in float64 (exact identities, free of float32 round-off)."""
    from garverse.body.anny_body import get_body

    return get_body(torch.float64)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


#: The category of the shared mini synthesis.
MINI_SYNTH_CATEGORY = "skirt"


def mini_synth_config():
    """The shared mini synthesis's config: the ``mini`` preset, one category, tiny simulations,
    64 px renders (~20-75 s on 2 cores)."""
    import dataclasses

    from garverse.synth.config import MINI

    tiny_sim = dataclasses.replace(MINI.drape, max_frames=6, min_frames=3, transition_frames=5, settle_frames=2,
                                   substeps=3)
    return dataclasses.replace(MINI, categories=(MINI_SYNTH_CATEGORY,), workers=1, drape=tiny_sim, deform=tiny_sim,
                               wrinkle=tiny_sim).with_image_size(64)


@pytest.fixture(scope="session")
def mini_synth_run(tmp_path_factory):
    """``(root, manifest)`` of one mini synthesis (:func:`mini_synth_config`) per test session,
    shared by tests/test_synth.py and tests/test_train.py; tests must not modify it."""
    from garverse.synth.runner import run_synth

    root = tmp_path_factory.mktemp("mini_synth")
    return root, run_synth(mini_synth_config(), root)


def ccp_copy(root, n_train=4, n_val=2, size=(48, 32)):
    """A tiny CCP-like directory (``shared/data/ccp``'s layout and label ids) of random photos with
    fixed label maps, for the parser's data, training and CLI tests."""
    import json

    from PIL import Image

    names = {0: "null", 2: "bag", 5: "blouse", 6: "bodysuit", 13: "coat", 14: "dress", 19: "hair", 25: "jeans",
             39: "shoes", 41: "skin", 42: "skirt"}
    meta = {str(k): v for k, v in names.items()}
    meta["garverse_categories"] = {"top": [5], "coat": [13], "pant": [25], "skirt": [42], "dress": [14],
                                   "unclear": [6], "non_garment": [2, 19, 39, 41], "background": [0]}
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(0)
    ids = [f"{i:04d}" for i in range(1, n_train + n_val + 1)]
    h, w = size
    for pid in ids:
        lab = np.zeros((h, w), np.uint8)
        lab[4:8, 12:20] = 19
        lab[8:24, 8:24] = 5
        lab[24:42, 10:22] = 25
        lab[42:46, 10:22] = 39
        lab[30:34, 2:6] = 6
        Image.fromarray(lab).save(root / "labels" / f"{pid}.png")
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(root / "images" / f"{pid}.jpg")
    (root / "labels.json").write_text(json.dumps(meta))
    (root / "split.json").write_text(json.dumps({"train": ids[:n_train], "val": ids[n_train:]}))
    return root
