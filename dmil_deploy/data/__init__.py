"""Demonstrations: in memory (Demo, Normalizer, the meta-training sampler), on disk (the dmil-demos/1 format), and
their collection with scripted experts."""
