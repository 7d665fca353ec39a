"""Perception: feature extractors (pure computation on arrays), marker tracking, and the
frame → markers → features pipeline.

Interface: :mod:`rtdom.perception.base`. Point features (:mod:`~rtdom.perception.points`),
HOW (:mod:`~rtdom.perception.how`), HOG and colour histogram (:mod:`~rtdom.perception.image`),
segmentation (:mod:`~rtdom.perception.segmentation`), marker tracking
(:mod:`~rtdom.perception.markers`), spec composition (:mod:`~rtdom.perception.spec`),
one camera frame to the feature vector, as the perception process, lockstep and training
run it (:mod:`~rtdom.perception.pipeline`), config (:mod:`~rtdom.perception.config`),
synthetic frames for tests (:mod:`~rtdom.perception.synthetic`). Nothing here imports ``rtdom.hal`` or
``rtdom.transport``; submodules are imported explicitly (importing the package is free).
"""
