"""garverse.models: the learned estimators' ``nn.Module`` s and the inputs they take.

- :mod:`garverse.models.coarse`: the coarse garment estimator (paper §4.1), image crop -> PCA
  coefficients of the category's garment model; :func:`~garverse.models.coarse.coarse_input`,
  :func:`~garverse.models.coarse.load_coarse_estimator`.
"""
