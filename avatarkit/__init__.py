"""avatarkit: animatable 3D Gaussian Splatting humans, composed from registered parts."""

import os

# PyTorch's OpenMP workers spin for 300,000 turns after every parallel op by default. When
# other processes share the cores, the spinning takes the cores the main thread needs: the
# demo's training step measured 513 ms that way against 58 ms with sleeping workers on a
# busy 2-core machine. Sleeping at once (PASSIVE alone) costs a quiet machine a wake-up per
# op; a short spin first is 1.6x faster there and up to 1.6x slower on fully shared cores
# (docs/benchmarks.md). The cpu rasterizer runs on its own threads and depends on neither.
# They only take effect when torch has not been imported yet; users can override both.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("GOMP_SPINCOUNT", "10000")

__version__ = "0.1.0"
