"""avatarkit: animatable 3D Gaussian Splatting humans, composed from registered parts."""

import os

# PyTorch's OpenMP workers spin after every parallel op by default. When other processes
# share the cores, the spinning takes the cores the main thread needs: the demo's training
# step measured 372 ms with libgomp's default waiting against 60 ms with sleeping workers
# on a busy 2-core machine (benchmarks/bench_rasterizer.py, docs/benchmarks.md). The cpu
# rasterizer runs on its own threads and does not depend on this setting. It only takes
# effect when torch has not been imported yet; users can still override it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
