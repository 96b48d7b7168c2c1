"""Style spaces: one documented parameter vector per category.

Every parameter is a named scalar with a physical or normalised meaning and a range. The garment
program (``garverse.garment.program``) turns a style vector into vertex positions of the
category's fixed template topology. Ranges are chosen to span real garments: mini to floor-length
skirts and dresses, pencil to circle flare, sleeveless to long sleeves, shorts to full trousers,
fitted to oversized coats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.core.categories import Category, validate_category


@dataclass(frozen=True)
class StyleParam:
    """One style parameter.

    Attributes:
        name: identifier.
        low, high: valid range (inclusive).
        default: the template's value.
        unit: "m" (metres), "frac" (0..1 normalised along a body measurement) or "1".
        doc: what it controls.
    """

    name: str
    low: float
    high: float
    default: float
    unit: str
    doc: str


def _p(name, low, high, default, unit, doc) -> StyleParam:
    return StyleParam(name, float(low), float(high), float(default), unit, doc)


_LENGTH_SKIRT = "hem height: 0 = mini (4 cm below the crotch) ... 1 = floor (3 cm below the ankle joints)"
_RISE = "waistline: 0 = low-rise (8 cm above the widest hip) ... 1 = natural waist"
_FLARE = "hem flare: 0 = pencil (hangs straight from the hips) ... 1 = circle (widens 1 m per metre of length)"
_SLEEVE_W = "sleeve ease added to the arm's half-widths: 0 = fitted (+8 mm) ... 1 = wide (+5.3 cm), falling straight"
_NECK_D = "front neckline depth below the neck base [m]"
_NECK_W = "neck opening half-width beyond the neck's radius + 1 cm [m]"

STYLE_SPACES: dict[str, tuple[StyleParam, ...]] = {
    "skirt": (
        _p("length", 0.0, 1.0, 0.35, "frac", _LENGTH_SKIRT),
        _p("rise", 0.0, 1.0, 0.7, "frac", _RISE),
        _p("flare", 0.0, 1.0, 0.3, "frac", _FLARE),
        _p("ease", 0.005, 0.05, 0.015, "m", "looseness at the waist and hips [m]"),
    ),
    "pant": (
        _p("leg_length", 0.0, 1.0, 1.0, "frac", "0 = shorts (hem 6 cm below the crotch) ... 1 = full length (ankle)"),
        _p("rise", 0.0, 1.0, 0.5, "frac", _RISE),
        _p("leg_width", 0.0, 1.0, 0.3, "frac", "leg ease: 0 = skinny (+5 mm) ... 1 = wide-leg (+8 cm)"),
        _p("flare", 0.0, 1.0, 0.1, "frac", "extra widening below the knee: 0 = straight ... 1 = +8 cm bell-bottom"),
        _p("ease", 0.005, 0.04, 0.012, "m", "looseness at the waist and hips [m]"),
    ),
    "top": (
        _p("length", 0.0, 1.0, 0.6, "frac", "hem height: 0 = cropped (just above the natural waist) ... 1 = tunic (12 cm below the hips)"),
        _p("ease", 0.01, 0.06, 0.025, "m", "looseness of the body: fitted ... oversized [m]"),
        _p("sleeve_length", 0.06, 1.0, 0.35, "frac", "sleeve length as a fraction of shoulder-to-wrist: cap ... long"),
        _p("sleeve_width", 0.0, 1.0, 0.3, "frac", _SLEEVE_W),
        _p("neck_depth", 0.0, 0.14, 0.04, "m", _NECK_D),
        _p("neck_width", 0.0, 0.06, 0.01, "m", _NECK_W),
    ),
    "coat": (
        _p("length", 0.0, 1.0, 0.4, "frac", "hem height: 0 = hip (5 cm below the widest hip) ... 1 = ankle"),
        _p("ease", 0.03, 0.12, 0.05, "m", "looseness of the body: fitted ... oversized [m]"),
        _p("flare", 0.0, 0.6, 0.1, "frac", _FLARE),
        _p("sleeve_length", 0.5, 1.0, 0.95, "frac", "sleeve length as a fraction of shoulder-to-wrist"),
        _p("sleeve_width", 0.2, 1.0, 0.5, "frac", _SLEEVE_W),
        _p("neck_depth", 0.0, 0.18, 0.05, "m", _NECK_D),
        _p("neck_width", 0.0, 0.06, 0.02, "m", _NECK_W),
    ),
    "dress": (
        _p("length", 0.0, 1.0, 0.4, "frac", _LENGTH_SKIRT),
        _p("ease", 0.01, 0.06, 0.02, "m", "looseness of the bodice [m]"),
        _p("flare", 0.0, 1.0, 0.35, "frac", _FLARE),
        _p("sleeve_length", 0.0, 1.0, 0.0, "frac", "0 = sleeveless (arm opening at the armhole) ... 1 = long sleeves"),
        _p("sleeve_width", 0.0, 1.0, 0.2, "frac", _SLEEVE_W),
        _p("neck_depth", 0.02, 0.2, 0.06, "m", _NECK_D),
        _p("neck_width", 0.0, 0.06, 0.02, "m", _NECK_W),
    ),
}


@dataclass(frozen=True)
class StyleSpace:
    """The style space of one category."""

    category: Category
    params: tuple[StyleParam, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def low(self) -> np.ndarray:
        return np.array([p.low for p in self.params])

    @property
    def high(self) -> np.ndarray:
        return np.array([p.high for p in self.params])

    @property
    def default(self) -> np.ndarray:
        return np.array([p.default for p in self.params])

    def __len__(self) -> int:
        return len(self.params)

    def validate(self, style: np.ndarray) -> np.ndarray:
        s = np.asarray(style, dtype=np.float64)
        if s.shape != (len(self),):
            raise ValueError(f"{self.category} style vector must have {len(self)} entries {self.names}, got {s.shape}")
        if not np.isfinite(s).all():
            raise ValueError("style vector has non-finite entries")
        bad = (s < self.low - 1e-9) | (s > self.high + 1e-9)
        if bad.any():
            names = [self.names[i] for i in np.flatnonzero(bad)]
            raise ValueError(f"{self.category} style out of range for {names}")
        return s

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform over the box: every corner of the space (mini/floor, pencil/circle...) is reachable."""
        return rng.uniform(self.low, self.high)

    def as_dict(self, style: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.validate(style))}

    def from_dict(self, d: dict[str, float]) -> np.ndarray:
        unknown = set(d) - set(self.names)
        if unknown:
            raise ValueError(f"unknown {self.category} style parameters {sorted(unknown)}")
        return self.validate(np.array([d.get(p.name, p.default) for p in self.params]))

    def describe(self) -> list[dict]:
        return [{"name": p.name, "low": p.low, "high": p.high, "default": p.default, "unit": p.unit, "doc": p.doc}
                for p in self.params]


def style_space(category: str) -> StyleSpace:
    cat = validate_category(category)
    return StyleSpace(cat, STYLE_SPACES[cat])
