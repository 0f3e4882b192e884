"""Raw footage to a dataset: frames, undistortion, masks and rig calibration (``avatarkit preprocess``)."""

from avatarkit.preprocess.pipeline import PreprocessSettings, preprocess

__all__ = ["PreprocessSettings", "preprocess"]
