"""Amortisation of the collection fit into networks f (shape, texture) and g (camera), and the comparison.

* :mod:`learn.encoder`   ResNet-18 in plain torch -> 256 x 4 x 4 latent (docs/conventions.md#networks)
* :mod:`learn.networks`  f and g heads, :class:`~learn.networks.AmortizedNet`, :class:`~learn.networks.Prediction`
* :mod:`learn.decoder`   codes -> meshes, UV textures, soft renders (the RUN's morphable model)
* :mod:`learn.data`      distillation targets from a RUN, crops and augmentation with exact cameras (docs/conventions.md#crops)
* :mod:`learn.losses`    quaternion / camera / code losses (docs/conventions.md#networks)
* :mod:`learn.train`     ``train_amortized`` (scripts/amortize.py)
* :mod:`learn.inference` :class:`~learn.inference.Predictor`, ``predict_file`` (scripts/predict.py)
* :mod:`learn.warmstart` predictions -> fitter states (refinement with the learned model frozen)
* :mod:`learn.compare`   amortised vs test-time optimisation vs amortised + refinement (scripts/compare.py)
* :mod:`learn.views`     pictures of a prediction
"""
