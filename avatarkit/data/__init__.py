"""Datasets: frame records, the ``nersemble`` loader and synthetic subjects.

``DATASETS.build({"name": "synth", "kind": "head"})`` or
``DATASETS.build({"name": "nersemble", "root": ...})`` gives a :class:`DatasetFormat`.
"""

from avatarkit.data.base import DATASETS, SPLITS, DatasetFormat, Frame
from avatarkit.data import nersemble, synth  # noqa: F401  (register the formats)

__all__ = ["DATASETS", "SPLITS", "DatasetFormat", "Frame"]
