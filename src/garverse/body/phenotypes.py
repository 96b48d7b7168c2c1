"""Sampling body shapes: anny phenotype ranges of the adults the dataset and the trainers dress."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from garverse.core.body import PHENOTYPE_LABELS


@dataclass(frozen=True)
class PhenotypeRanges:
    """Uniform ranges (low, high) of anny's six phenotypes, each in [0, 1] (adults: anny age 0.5 is
    ~25 years). Field order is :data:`garverse.core.body.PHENOTYPE_LABELS`."""

    gender: tuple[float, float] = (0.0, 1.0)
    age: tuple[float, float] = (0.45, 0.9)
    muscle: tuple[float, float] = (0.2, 0.8)
    weight: tuple[float, float] = (0.2, 0.85)
    height: tuple[float, float] = (0.15, 0.9)
    proportions: tuple[float, float] = (0.3, 0.7)

    def __post_init__(self) -> None:
        if tuple(self.__dataclass_fields__) != PHENOTYPE_LABELS:
            raise RuntimeError("PhenotypeRanges fields must follow PHENOTYPE_LABELS")
        for name in PHENOTYPE_LABELS:
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"phenotype range {name}=({lo}, {hi}) must satisfy 0 <= low <= high <= 1")

    @classmethod
    def from_dict(cls, d: dict) -> PhenotypeRanges:
        return cls(**{k: tuple(float(x) for x in v) for k, v in d.items()})

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in asdict(self).items()}


#: The adults of the dataset (the ranges every synthesis so far used).
ADULTS = PhenotypeRanges()


def sample_phenotypes(rng: np.random.Generator, ranges: PhenotypeRanges = ADULTS) -> np.ndarray:
    """(6,) float64 phenotypes, each uniform in its range, drawn in PHENOTYPE_LABELS order (one
    ``rng.uniform`` call per phenotype, so a seed gives the same bodies as before the ranges moved)."""
    return np.array([rng.uniform(*getattr(ranges, k)) for k in PHENOTYPE_LABELS])
