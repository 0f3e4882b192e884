"""The numba runtime the cpu kernels share: JIT settings and the user-cache location of
the compiled code (``jit``), the worker pool that runs ``nogil`` kernels on every core
(``pool``), and the registry of kernel modules that ``precompile`` compiles ahead of use
(``cache``).

It sits below every room that has kernels (the ``cpu`` rasterizer, the training loss's L1 +
SSIM, GART's voxel lookup) and imports none of them, so those rooms depend on this one and
not on each other. Every kernel takes CPU tensors only; each has a device-generic twin in
PyTorch beside it, tested against it (docs/architecture.md).
"""
