"""Style spaces: one documented parameter vector per category.

The parameters are data in each category's spec (``garverse.core.categories``). Every parameter
is a named scalar with a physical or normalised meaning and a range. The garment
program (``garverse.garment.program``) turns a style vector into vertex positions of the
category's fixed template topology. Ranges are chosen to span real garments: mini to floor-length
skirts and dresses, pencil to circle flare, sleeveless to long sleeves, shorts to full trousers,
fitted to oversized coats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.core.categories import Category, StyleParam, category_spec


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
        """Over the whole box, so every corner of the space (mini/floor, pencil/circle...) is reachable:
        uniform per parameter, or denser near ``low`` for a parameter with ``skew`` > 1
        (``StyleParam.skew``). Unskewed parameters get exactly ``rng.uniform(low, high)``'s values."""
        u = rng.random(len(self))
        skew = np.array([p.skew for p in self.params])
        return self.low + (self.high - self.low) * np.where(skew == 1.0, u, u ** skew)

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
    """The style space of ``category`` (its parameters live in the category's spec)."""
    spec = category_spec(category)
    return StyleSpace(spec.name, spec.style)
