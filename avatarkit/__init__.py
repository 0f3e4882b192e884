"""avatarkit: animatable 3D Gaussian Splatting humans, composed from registered parts."""

__version__ = "0.1.0"
