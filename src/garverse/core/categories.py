"""The five garment categories. Categories are data: everything category-specific lives in the
template registry (``garverse.garment.templates``), never in per-category code paths."""

from typing import Literal, get_args

Category = Literal["dress", "skirt", "coat", "top", "pant"]
CATEGORIES: tuple[str, ...] = get_args(Category)


def validate_category(name: str) -> Category:
    """Return ``name`` as a :data:`Category` or raise ``ValueError`` listing the valid names."""
    if name not in CATEGORIES:
        raise ValueError(f"unknown garment category {name!r}; expected one of {', '.join(CATEGORIES)}")
    return name  # type: ignore[return-value]
