"""Datasets: frame records, the dataset formats and synthetic subjects.

``DATASETS.build({"name": "synth", "kind": "head"})`` or
``DATASETS.build({"name": "zjumocap", "root": ...})`` gives a :class:`DatasetFormat`.
Formats: ``nersemble`` (GaussianAvatars layout), ``peoplesnapshot`` (InstantAvatar
layout), ``zjumocap``, ``colmap`` (any COLMAP-calibrated rig) and ``synth``.
"""

from avatarkit.data.base import DATASETS, SPLITS, DatasetFormat, Frame
from avatarkit.data import colmap, nersemble, peoplesnapshot, synth, zjumocap  # noqa: F401  (register the formats)

__all__ = ["DATASETS", "SPLITS", "DatasetFormat", "Frame"]
