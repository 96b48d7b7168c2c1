"""garverse.train: trainers of the learned parts.

- :mod:`garverse.train.loop`: the generic loop (``TrainConfig``, presets, :func:`~garverse.train.loop.train`).
- :mod:`garverse.train.coarse`: the coarse garment estimator on a synthesis (``garverse train coarse``).
- :mod:`garverse.train.landmark_calibration`: MediaPipe-on-anny landmark offsets.
"""
