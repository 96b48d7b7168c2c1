"""garverse: standalone 3D garment meshes from a single photo (GarVerseLOD, TOG 2024).

Layers, bottom to top (lower layers never import higher ones):
``core`` (typed data) -> ``geometry`` (pure functions) -> ``body``, ``garment``, ``sim``, ``render``
-> ``synth``, ``register``, ``evaluate``, ``recon`` (stages) -> ``cli`` (thin entry points).
Frames, units and camera conventions: ``docs/conventions.md``.
"""

__version__ = "0.1.0"
