"""perception: camera images in, image features (probe tip, light centre) and contact height out.

Public API: :func:`~services.perception.service.bootstrap`, :func:`~services.perception.service.run`,
:class:`~services.perception.config.PerceptionConfig`, :class:`~services.perception.pipeline.Pipeline`
(the torch estimator) and :class:`~services.perception.pipeline.Estimator` (its interface).
This package never reads simulation truth: it sees only what the cameras of a real system see.
"""
