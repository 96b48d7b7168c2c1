"""Configuration of the LOD dataset synthesis stage (``garverse synth``)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from garverse.body.phenotypes import ADULTS, PhenotypeRanges
from garverse.core.categories import CATEGORIES, validate_category
from garverse.io.config_dict import dataclass_from_dict
from garverse.io.layout import DATABASES  # noqa: F401  (re-exported: the databases, in build order)
from garverse.render.appearance import AppearanceConfig
from garverse.render.cameras import CameraConfig
from garverse.sim.config import DEFORM_FAST, DRAPE_FAST, TEST, WRINKLE_FAST, SimConfig

#: Version of the synthesis manifest's content (``synth_schema_version`` in every synth manifest).
#: 2: the config gained ``camera`` (which now holds the render size; ``image_size`` was a field)
#: and ``appearance``; render views gained the garment's back layer (render-set schema 2).
SYNTH_SCHEMA_VERSION = 2

#: Ways of carrying a deformation pair's offsets T to a fine sample (``SynthConfig.deformation_transfer``).
DEFORMATION_TRANSFERS = ("index", "nearest")


@dataclass(frozen=True)
class SynthConfig:
    """One synthesis run. Counts are per category.

    The three basic databases are smaller than the fine dataset, as in the paper (dress: 863 style
    / 86 detail / 622 deformation garments feeding 5,000 fine samples, i.e. ratios 0.17 / 0.017 /
    0.12); by default their sizes follow from ``num_fine`` through the same ``*_per_fine`` ratios.
    """

    categories: tuple[str, ...] = CATEGORIES
    """Garment categories to synthesise."""
    num_fine: int = 20
    """Fine garments (with renders) per category."""
    style_per_fine: float = 0.17
    """Garment Style database size as a fraction of ``num_fine`` (at least ``min_style``)."""
    detail_per_fine: float = 0.02
    """Local Detail database size as a fraction of ``num_fine`` (at least 1)."""
    deformation_per_fine: float = 0.12
    """Garment Deformation database size as a fraction of ``num_fine`` (at least 1)."""
    min_style: int = 3
    """Smallest style database (interpolation needs several garments)."""
    seed: int = 0
    """Master seed; every item's seed derives from (seed, database, category, index)."""
    workers: int = 2
    """Worker processes (one simulation per process; warp's CPU kernels are single-threaded)."""
    renders_per_sample: int = 2
    """Random camera views rendered per fine sample."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Distribution of the render cameras, and the render size (``width`` = ``height``, pixels; the
    one place it is set: :meth:`with_image_size`, :attr:`image_size`)."""
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    """Distribution of the colour images' appearance (materials, patterns, lights, backgrounds)."""
    styles_per_interpolation: int = 2
    """Style garments mixed into each M_C (random convex weights)."""
    test_fraction: float = 0.2
    """Fraction of fine samples in the held-out test split."""
    detail_smoothing_iterations: int = 40
    """Taubin iterations that turn a wrinkled L_F into its smooth counterpart L_C."""
    skin_smoothing_iterations: int = 10
    """Diffusion of transferred skinning weights over the garment (0 = the paper's weights)."""
    pose_keyframes: int = 4
    """Body keyframes from rest to the target pose in a deformation simulation."""
    with_other_garments: bool = True
    """Render fine samples with a garment of a complementary category worn with them."""
    deformation_transfer: str = "nearest"
    """How a deformation pair's offsets T reach a fine sample's M_L (docs/dataset.md): ``"index"``,
    vertex by vertex (the paper's Eq. 2), or ``"nearest"``, read at the closest point of D_T
    (``garment.compose.transfer_offsets``; since session 18). A run written before the field has
    ``"index"`` (:meth:`from_dict`)."""
    transfer_smoothing_iterations: int = 5
    """With ``"nearest"``: steps of ``garment.compose.smooth_offsets`` on the carried offsets, which
    mend the spikes where two layers of D_T lie close (since session 19; a run written before the
    field has 0)."""
    phenotypes: PhenotypeRanges = ADULTS
    """Ranges of the sampled bodies' anny phenotypes (deformation database)."""
    drape: SimConfig = field(default_factory=lambda: DRAPE_FAST)
    deform: SimConfig = field(default_factory=lambda: DEFORM_FAST)
    wrinkle: SimConfig = field(default_factory=lambda: WRINKLE_FAST)

    def __post_init__(self) -> None:
        for c in self.categories:
            validate_category(c)
        if not self.categories:
            raise ValueError("no categories given")
        if self.num_fine <= 0:
            raise ValueError(f"count must be positive, got {self.num_fine}")
        if self.workers <= 0:
            raise ValueError(f"workers must be positive, got {self.workers}")
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError("test_fraction must be in (0, 1)")
        if self.renders_per_sample < 0 or self.camera.width < 32:
            raise ValueError("renders_per_sample must be >= 0 and image_size >= 32")
        if self.deformation_transfer not in DEFORMATION_TRANSFERS:
            raise ValueError(f"deformation_transfer must be one of {DEFORMATION_TRANSFERS}, "
                             f"got {self.deformation_transfer!r}")
        if self.transfer_smoothing_iterations < 0:
            raise ValueError(f"transfer_smoothing_iterations must be >= 0, got {self.transfer_smoothing_iterations}")
        if self.camera.width != self.camera.height:
            raise ValueError(f"renders are square: camera width {self.camera.width} != height {self.camera.height}")

    @property
    def image_size(self) -> int:
        """Render width = height, pixels (from :attr:`camera`)."""
        return self.camera.width

    def with_image_size(self, size: int) -> "SynthConfig":
        """The same config rendering ``size`` x ``size`` images."""
        return replace(self, camera=replace(self.camera, width=int(size), height=int(size)))

    @classmethod
    def from_dict(cls, d: dict) -> "SynthConfig":
        """Inverse of ``dataclasses.asdict`` after a JSON round trip (a manifest's ``config``). A
        config written before ``deformation_transfer`` existed composed its samples by ``"index"``,
        and one written before ``transfer_smoothing_iterations`` did not smooth."""
        return dataclass_from_dict(cls, {"deformation_transfer": "index", "transfer_smoothing_iterations": 0, **d})

    def count(self, database: str) -> int:
        if database == "fine":
            return self.num_fine
        if database == "style":
            return max(self.min_style, round(self.style_per_fine * self.num_fine))
        ratio = self.detail_per_fine if database == "detail" else self.deformation_per_fine
        return max(1, round(ratio * self.num_fine))


def transfer_flag(config_dict: dict) -> str:
    """The ``garverse synth`` flags that remake the deformation transfer of a run's manifest
    ``config`` (``""`` for the defaults), for the provenance of networks trained on it."""
    cfg = SynthConfig.from_dict(config_dict)
    flags = ""
    if cfg.deformation_transfer != SynthConfig.deformation_transfer:
        flags += f" --deformation-transfer {cfg.deformation_transfer}"
    if (cfg.deformation_transfer == "nearest"
            and cfg.transfer_smoothing_iterations != SynthConfig.transfer_smoothing_iterations):
        flags += f" --transfer-smoothing {cfg.transfer_smoothing_iterations}"
    return flags


#: Shipped defaults: a small dataset of every category with 512 px renders.
DEFAULT = SynthConfig()

#: Small enough for tests and the README's quick run: 2 fine samples per category, tiny sims.
MINI = replace(DEFAULT, num_fine=2, min_style=2, renders_per_sample=1, detail_smoothing_iterations=20,
               drape=TEST, deform=TEST, wrinkle=TEST).with_image_size(128)

#: Training data of the learned estimators (issue 8): 200 fine samples per category from 34 style
#: garments (K = 32 PCA components need at least 33), 4 detail and 16 deformation pairs, two 256 px
#: views per sample. Its three databases are simulated once (about 1-2.5 min of one core per item)
#: and committed packed (``synth.pack``, ``data/lod/``); ``garverse synth --preset train`` unpacks
#: them and composes and renders only the fine samples (a few seconds each).
TRAIN = replace(DEFAULT, num_fine=200, style_per_fine=0.17, detail_per_fine=0.02,
                deformation_per_fine=0.08).with_image_size(256)

PRESETS: dict[str, SynthConfig] = {"default": DEFAULT, "mini": MINI, "train": TRAIN}
