"""avatarkit: animatable 3D Gaussian Splatting humans, composed from registered parts."""

import os

# Spinning OpenMP workers turn every small torch op into milliseconds of waiting as soon as
# another process (or numba's own threads) competes for the cores: an SSIM step measured
# 8 ms with sleeping workers and 250-350 ms with spinning ones on a busy 2-core machine.
# It only takes effect when torch has not been imported yet; users can still override it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
