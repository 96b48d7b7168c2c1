"""garverse.sim: cloth simulation (newton on warp, CPU) behind one small interface.

``drape`` (Garment Style database), ``deform`` (Garment Deformation database) and ``wrinkle``
(Local Detail database) take and return plain numpy / ``TriMesh`` data; see docs/simulation.md.
Importing this package does not import warp or newton; the first simulation does.
"""

from garverse.sim.api import SimResult, deform, drape, edge_strain, wrinkle
from garverse.sim.config import (
    BASE,
    DEFORM_FAST,
    DRAPE_FAST,
    PRESETS,
    TEST,
    WRINKLE_FAST,
    ClothMaterial,
    SimConfig,
    Wind,
)

__all__ = [
    "BASE", "DEFORM_FAST", "DRAPE_FAST", "PRESETS", "TEST", "WRINKLE_FAST",
    "ClothMaterial", "SimConfig", "SimResult", "Wind", "deform", "drape", "edge_strain", "wrinkle",
]
