"""The five garment categories: one :class:`CategorySpec` per category, the one registry of
everything category-specific (stable class id, panel layout, boundary names and order, style space,
program constants, companion garment, registration schedule). Code reads the spec; there are no
per-category code paths or parallel tables elsewhere.

Class ids are stable: they index a classifier's outputs and seed the dataset
(``synth.items.item_seed``), so a new category gets the next free id and no id is ever reused or
reordered. ``CATEGORIES`` lists the names in class-id order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

Category = Literal["dress", "skirt", "coat", "top", "pant"]

#: Panel layout shapes (``garverse.garment.layouts``): a tube (skirt), trousers (pant), or a
#: torso under a yoke continuing into two sleeves (top, coat, dress).
LayoutKind = Literal["tube", "trousers", "tee"]
#: Where a garment sits on the body (the garment masks' layout, a parser's classes).
BodyRegion = Literal["upper", "lower", "full"]
#: Registration schedule (``garverse.register.config``): the base NICP schedule, one that starts
#: stiffer (long loose garments: the far hem must not fold in before the landmarks pull it), or one
#: whose last stage stays stiffer (two legs must not swap correspondences).
RegistrationSchedule = Literal["base", "stiff_start", "stiff_end"]
#: Body heights (``garverse.garment.measure.BodyMeasurements.z_<name>``) a program anchors to.
BodyHeight = Literal["ankle", "crotch", "hip", "waist", "chest", "armpit"]


@dataclass(frozen=True)
class LayoutDims:
    """Lattice sizes (cells). Unused fields are 0 for a kind.

    tube:     rows, cols (= cells across one panel).
    trousers: leg_rows (hem->crotch), band_rows (crotch->waist), leg_cols (per leg), gap_cols.
    tee:      torso_rows (hem->armpit), yoke_rows (armpit->shoulder, = sleeve width rows),
              torso_cols, sleeve_cols (per sleeve, armhole->cuff), neck_cols (neck opening width),
              collar_rows (a collar band on the neck opening; 0 = none), front_opening (the front
              panel is cut open up its middle: an open-front coat).
    """

    kind: LayoutKind
    rows: int = 0
    cols: int = 0
    leg_rows: int = 0
    band_rows: int = 0
    leg_cols: int = 0
    gap_cols: int = 0
    torso_rows: int = 0
    yoke_rows: int = 0
    torso_cols: int = 0
    sleeve_cols: int = 0
    neck_cols: int = 0
    collar_rows: int = 0
    front_opening: bool = False


@dataclass(frozen=True)
class StyleParam:
    """One style parameter.

    Attributes:
        name: identifier.
        low, high: valid range (inclusive).
        default: the template's value.
        unit: "m" (metres), "frac" (0..1 normalised along a body measurement) or "1".
        doc: what it controls.
        skew: sampling density of the style databases: value = low + (high - low) * u**skew with
            u uniform on [0, 1); 1 = uniform, > 1 favours values near ``low`` (where real garments
            are, e.g. coat lengths).
    """

    name: str
    low: float
    high: float
    default: float
    unit: str
    doc: str
    skew: float = 1.0


@dataclass(frozen=True)
class TeeProgram:
    """Constants of the ``tee`` garment program (``garverse.garment.program``).

    The hem's height is ``z_short + length * (z_long - z_short)`` with
    ``z_short = z_<hem_short[0]> + hem_short[1]`` and likewise ``z_long`` (metres); the body hangs
    straight from ``z_<hang_from>`` blended by ``hang`` (0 = follows the body to the hips,
    1 = straight); ``has_flare`` says whether the style's ``flare`` widens the hem.
    """

    hem_short: tuple[BodyHeight, float]
    hem_long: tuple[BodyHeight, float]
    hang: float
    hang_from: BodyHeight
    has_flare: bool
    sleeve_taper: float = 0.0
    """Fraction of the sleeve's ease and straight fall (``sleeve_width``) lost from the armhole to
    the cuff: 0 = as wide at the cuff as at the armhole; a coat keeps a roomy armhole over a
    narrower cuff."""


@dataclass(frozen=True)
class CategorySpec:
    """Everything category-specific, as data.

    Attributes:
        name: the category.
        class_id: stable integer id (classifier index, dataset seed component).
        region: where it sits on the body.
        layout: the panel lattice.
        boundaries: boundary loop names in template order (what simulations hold is the layout's:
            the waist row, or the neckline seam of ``tee`` garments; ``GarmentTemplate.held``).
        style: the style space's parameters, in vector order.
        companion: the garment of another category worn with it in renders (None: worn alone).
        registration: the registration schedule.
        tee: program constants for ``tee`` layouts (None for the others).
    """

    name: Category
    class_id: int
    region: BodyRegion
    layout: LayoutDims
    boundaries: tuple[str, ...]
    style: tuple[StyleParam, ...]
    companion: Category | None
    registration: RegistrationSchedule
    tee: TeeProgram | None = None

    def __post_init__(self) -> None:
        if (self.layout.kind == "tee") != (self.tee is not None):
            raise ValueError(f"{self.name}: tee program constants go with (and only with) a tee layout")


def _p(name, low, high, default, unit, doc, skew=1.0) -> StyleParam:
    return StyleParam(name, float(low), float(high), float(default), unit, doc, float(skew))


_LENGTH_SKIRT = "hem height: 0 = mini (4 cm below the crotch) ... 1 = floor (3 cm below the ankle joints)"
_RISE = "waistline: 0 = low-rise (8 cm above the widest hip) ... 1 = natural waist"
_FLARE = "hem flare: 0 = pencil (hangs straight from the hips) ... 1 = circle (widens 1 m per metre of length)"
_SLEEVE_W = "sleeve ease added to the arm's half-widths: 0 = fitted (+8 mm) ... 1 = wide (+5.3 cm), falling straight"
_NECK_D = "front neckline depth below the neck base [m]"
_NECK_W = "neck opening half-width beyond the neck's radius + 1 cm [m]"
_COLLAR_H = "collar band width [m]: 0.01 = a binding (no collar) ... a tall or wide collar"
_COLLAR_F = "0 = stand collar ... 1 = folded down over a stand of half its width (shirt collar)"

#: Lattice sizes put every template in the 4k-12k vertex range with edge lengths of ~1-2.5 cm on
#: the mean body. Defaults (the templates) are ordinary garments with ordinary openings: a T-shirt
#: (short-sleeve opening 39 cm around), straight full-length trousers (leg openings 39 cm), a
#: hip-length jacket worn slightly open with lapels and a folded collar (cuffs 34 cm), an above-knee skirt,
#: a sleeveless dress. Style ranges span real garments: mini to floor-length skirts and dresses, pencil
#: to circle flare, sleeveless to long sleeves, shorts to full trousers, fitted to oversized coats.
_SPECS: tuple[CategorySpec, ...] = (
    CategorySpec(
        "dress", 0, "full",
        LayoutDims("tee", torso_rows=76, yoke_rows=16, torso_cols=48, sleeve_cols=16, neck_cols=18),
        ("neck", "hem", "left_arm", "right_arm"),
        (
            _p("length", 0.0, 1.0, 0.4, "frac", _LENGTH_SKIRT),
            _p("ease", 0.01, 0.06, 0.02, "m", "looseness of the bodice [m]"),
            _p("flare", 0.0, 1.0, 0.35, "frac", _FLARE),
            _p("sleeve_length", 0.0, 1.0, 0.0, "frac", "0 = sleeveless (arm opening at the armhole) ... 1 = long sleeves"),
            _p("sleeve_width", 0.0, 1.0, 0.2, "frac", _SLEEVE_W),
            _p("neck_depth", 0.02, 0.2, 0.06, "m", _NECK_D),
            _p("neck_width", 0.0, 0.06, 0.02, "m", _NECK_W),
        ),
        companion=None, registration="stiff_start",
        tee=TeeProgram(("crotch", -0.04), ("ankle", -0.03), hang=0.0, hang_from="hip", has_flare=True),
    ),
    CategorySpec(
        "skirt", 1, "lower",
        LayoutDims("tube", rows=60, cols=48),
        ("waist", "hem"),
        (
            _p("length", 0.0, 1.0, 0.35, "frac", _LENGTH_SKIRT),
            _p("rise", 0.0, 1.0, 0.7, "frac", _RISE),
            _p("flare", 0.0, 1.0, 0.3, "frac", _FLARE),
            _p("ease", 0.005, 0.05, 0.015, "m", "looseness at the waist and hips [m]"),
        ),
        companion="top", registration="base",
    ),
    CategorySpec(
        "coat", 2, "full",
        LayoutDims("tee", torso_rows=64, yoke_rows=16, torso_cols=48, sleeve_cols=32, neck_cols=16,
                   collar_rows=6, front_opening=True),
        ("opening", "left_cuff", "right_cuff"),
        (
            # Skewed toward short coats: in CCP's train split (406 photos with a coat, blazer, jacket or
            # cardigan and the feet in view) its hem lies at a median 0.556 of the person's height
            # (quartiles 0.509 / 0.655, 90th percentile 0.72: a knee), i.e. mostly hip-length jackets,
            # where a uniform length put the median at mid-calf (benchmarks/bench_ccp_open_fronts.py
            # --lengths). u**3: median 0.125 (upper thigh), 90th percentile 0.73, ankle still reached.
            _p("length", 0.0, 1.0, 0.15, "frac", "hem height: 0 = hip (5 cm below the widest hip) ... 1 = ankle",
               skew=3.0),
            _p("ease", 0.03, 0.12, 0.04, "m", "looseness of the body: fitted ... oversized [m]"),
            _p("flare", 0.0, 0.6, 0.1, "frac", _FLARE),
            _p("sleeve_length", 0.5, 1.0, 0.95, "frac", "sleeve length as a fraction of shoulder-to-wrist"),
            _p("sleeve_width", 0.2, 1.0, 0.5, "frac", _SLEEVE_W + " (at the armhole; tapering to the cuff)"),
            _p("neck_depth", 0.0, 0.18, 0.05, "m", _NECK_D),
            _p("neck_width", 0.0, 0.06, 0.02, "m", _NECK_W),
            _p("front_overlap", -0.16, 0.08, -0.04, "m", "how far the fronts cross at the centre line [m]: "
               "< 0 open (a gap between the front edges), 0 edge to edge, > 0 buttoned with overlap"),
            _p("collar_height", 0.01, 0.09, 0.06, "m", _COLLAR_H),
            _p("collar_fold", 0.0, 1.0, 0.8, "frac", _COLLAR_F),
            _p("lapel_width", 0.0, 0.1, 0.05, "m", "lapels: each front's edge folded back over it above the "
               "break (a third of the way from the waist to the chest), this wide at the neckline seam [m]; "
               "0 = none (with a folded collar: a notched lapel)"),
        ),
        companion="pant", registration="stiff_start",
        tee=TeeProgram(("hip", -0.05), ("ankle", 0.02), hang=0.9, hang_from="chest", has_flare=True,
                       sleeve_taper=0.5),
    ),
    CategorySpec(
        "top", 3, "upper",
        LayoutDims("tee", torso_rows=40, yoke_rows=16, torso_cols=44, sleeve_cols=30, neck_cols=16, collar_rows=6),
        ("neck", "hem", "left_cuff", "right_cuff"),
        (
            _p("length", 0.0, 1.0, 0.6, "frac", "hem height: 0 = cropped (just above the natural waist) ... 1 = tunic (12 cm below the hips)"),
            _p("ease", 0.01, 0.06, 0.025, "m", "looseness of the body: fitted ... oversized [m]"),
            _p("sleeve_length", 0.06, 1.0, 0.35, "frac", "sleeve length as a fraction of shoulder-to-wrist: cap ... long"),
            _p("sleeve_width", 0.0, 1.0, 0.1, "frac", _SLEEVE_W),
            _p("neck_depth", 0.0, 0.14, 0.04, "m", _NECK_D),
            _p("neck_width", 0.0, 0.06, 0.01, "m", _NECK_W),
            _p("collar_height", 0.01, 0.08, 0.01, "m", _COLLAR_H),
            _p("collar_fold", 0.0, 1.0, 0.0, "frac", _COLLAR_F),
        ),
        companion="pant", registration="base",
        tee=TeeProgram(("waist", 0.02), ("hip", -0.12), hang=0.7, hang_from="chest", has_flare=False),
    ),
    CategorySpec(
        "pant", 4, "lower",
        LayoutDims("trousers", leg_rows=72, band_rows=18, leg_cols=22, gap_cols=4),
        ("waist", "left_leg", "right_leg"),
        (
            _p("leg_length", 0.0, 1.0, 1.0, "frac", "0 = shorts (hem 6 cm below the crotch) ... 1 = full length (6 cm above the ankle joint)"),
            _p("rise", 0.0, 1.0, 0.5, "frac", _RISE),
            _p("leg_width", 0.0, 1.0, 0.05, "frac", "leg ease: 0 = skinny (+5 mm, following the calf) ... 1 = wide-leg (+8 cm, falling straight from the thigh)"),
            _p("flare", 0.0, 1.0, 0.0, "frac", "extra widening below the knee: 0 = straight ... 1 = +8 cm bell-bottom"),
            _p("ease", 0.005, 0.04, 0.012, "m", "looseness at the waist and hips [m]"),
        ),
        companion="top", registration="stiff_end",
    ),
)

#: Every category's spec, by name.
CATEGORY_SPECS: dict[str, CategorySpec] = {s.name: s for s in _SPECS}
#: Category names in class-id order.
CATEGORIES: tuple[str, ...] = tuple(s.name for s in sorted(_SPECS, key=lambda s: s.class_id))

if set(CATEGORIES) != set(get_args(Category)) or [s.class_id for s in _SPECS] != list(range(len(_SPECS))):
    raise RuntimeError("category specs must cover Category once each with class ids 0..n-1")


def validate_category(name: str) -> Category:
    """Return ``name`` as a :data:`Category` or raise ``ValueError`` listing the valid names."""
    if name not in CATEGORY_SPECS:
        raise ValueError(f"unknown garment category {name!r}; expected one of {', '.join(CATEGORIES)}")
    return name  # type: ignore[return-value]


def category_spec(name: str) -> CategorySpec:
    """The spec of category ``name`` (``ValueError`` for an unknown name)."""
    return CATEGORY_SPECS[validate_category(name)]


def category_from_class_id(class_id: int) -> Category:
    """Inverse of ``category_spec(name).class_id``."""
    for s in _SPECS:
        if s.class_id == class_id:
            return s.name
    raise ValueError(f"no garment category has class id {class_id}")
