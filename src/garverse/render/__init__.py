"""garverse.render: exact maps (depth, camera-frame normals, labels, masks, face ids), shaded colour
images with random appearance, random cameras and preview sheets. See docs/rendering.md.

Modules, bottom to top: ``rasterizer`` (G-buffers; EGL or ray casting), ``cameras``, ``appearance``,
``preview``, ``views`` (render sets of one sample, and saving them).
"""
