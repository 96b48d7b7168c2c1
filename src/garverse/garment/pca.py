"""Statistical garment model (paper Eq. 4): G(alpha) = T_g + B_g(alpha), B_g(alpha) = sum_k alpha_k U_k.

PCA over the T-posed style garments of one category (all share the template topology). As in
the authors' code, coefficients are raw projections (not whitened): alpha = U^T (x - mean), with
orthonormal components U. 32 components by default; fewer when the database is smaller
(at most N - 1 for N garments), recorded in the model.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from garverse.core.categories import Category, validate_category
from garverse.io.atomic import atomic_path

NUM_COMPONENTS = 32


@dataclass(frozen=True)
class GarmentPCA:
    """Attributes:
        category: garment category.
        mean: (V, 3) float64 mean garment T_g [m] (world frame, rest pose of the mean body).
        components: (K, V*3) float64 orthonormal rows U_k.
        singular_values: (K,) of the centred data matrix.
        explained_variance_ratio: (K,).
    """

    category: Category
    mean: np.ndarray
    components: np.ndarray
    singular_values: np.ndarray
    explained_variance_ratio: np.ndarray

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    def encode(self, vertices: np.ndarray) -> np.ndarray:
        """(..., V, 3) garments -> (..., K) coefficients alpha."""
        x = np.asarray(vertices, dtype=np.float64)
        flat = (x - self.mean).reshape(*x.shape[:-2], -1)
        return flat @ self.components.T

    def decode(self, alpha: np.ndarray) -> np.ndarray:
        """(..., K) coefficients -> (..., V, 3) garments, G(alpha) (Eq. 4)."""
        a = np.asarray(alpha, dtype=np.float64)
        flat = a @ self.components
        return self.mean + flat.reshape(*a.shape[:-1], *self.mean.shape)

    def save(self, path: str | os.PathLike, compact: bool = False) -> None:
        """``compact``: the mean in float32 and the components in float16 (a quarter of the size;
        the shipped models). Decoding then differs by at most ~1e-3 of a coefficient's effect (the
        components' relative precision 2^-11), e.g. ~5 µm per vertex for a coefficient of 0.5 m:
        far below the garments' millimetre scale. :meth:`load` returns float64 either way."""
        mean, comps = ((self.mean.astype(np.float32), self.components.astype(np.float16)) if compact
                       else (self.mean, self.components))
        with atomic_path(Path(path)) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, category=np.array(self.category), mean=mean,
                                    components=comps, singular_values=self.singular_values,
                                    explained_variance_ratio=self.explained_variance_ratio)

    def compacted(self) -> "GarmentPCA":
        """This model as :meth:`save` (``compact=True``) stores it, read back (float64 arrays)."""
        return GarmentPCA(self.category, self.mean.astype(np.float32).astype(np.float64),
                          self.components.astype(np.float16).astype(np.float64),
                          np.asarray(self.singular_values, np.float64),
                          np.asarray(self.explained_variance_ratio, np.float64))

    @staticmethod
    def load(path: str | os.PathLike) -> "GarmentPCA":
        with np.load(Path(path)) as d:
            return GarmentPCA(validate_category(str(d["category"])), d["mean"].astype(np.float64),
                              d["components"].astype(np.float64), d["singular_values"].astype(np.float64),
                              d["explained_variance_ratio"].astype(np.float64))


def fit_pca(category: str, garments: np.ndarray, num_components: int = NUM_COMPONENTS) -> GarmentPCA:
    """Fit on (N, V, 3) garments of one category. Uses an SVD of the centred (N x 3V) matrix."""
    x = np.asarray(garments, dtype=np.float64)
    if x.ndim != 3 or x.shape[0] < 2:
        raise ValueError("PCA needs at least two garments of shape (V, 3)")
    mean = x.mean(axis=0)
    centred = (x - mean).reshape(len(x), -1)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(num_components, len(x) - 1, vt.shape[0])
    var = s ** 2
    ratio = var[:k] / max(var.sum(), 1e-30)
    return GarmentPCA(validate_category(category), mean, vt[:k], s[:k], ratio)


def reconstruction_error_mm(model: GarmentPCA, garments: np.ndarray) -> dict[str, float]:
    """Per-vertex Euclidean error of decode(encode(x)) in millimetres: mean and max over garments."""
    x = np.asarray(garments, dtype=np.float64)
    err = np.linalg.norm(model.decode(model.encode(x)) - x, axis=-1) * 1000.0
    return {"mean_mm": float(err.mean()), "max_mm": float(err.max()),
            "per_garment_mean_mm": [float(e) for e in err.mean(axis=1)]}


def component_stds(model: GarmentPCA, num_garments: int) -> np.ndarray:
    """(K,) standard deviation of each coefficient over the N garments the model was fitted on:
    sigma_k = s_k / sqrt(N - 1) (s_k the singular values of the centred data)."""
    return np.asarray(model.singular_values, np.float64) / np.sqrt(max(int(num_garments) - 1, 1))


def shipped_pca_dir() -> Path:
    from importlib import resources

    return Path(str(resources.files("garverse"))) / "assets" / "pca"


@functools.lru_cache(maxsize=None)
def load_shipped_pca(category: str) -> tuple[GarmentPCA, np.ndarray] | None:
    """The shipped statistical garment model of ``category`` (``assets/pca/<category>.npz``, made as
    its ``provenance.json`` says) and its per-component stds; None when none is shipped."""
    import json

    cat = validate_category(category)
    path = shipped_pca_dir() / f"{cat}.npz"
    if not path.is_file():
        return None
    prov = json.loads((shipped_pca_dir() / "provenance.json").read_text())
    model = GarmentPCA.load(path)
    return model, component_stds(model, prov["models"][cat]["num_garments"])
