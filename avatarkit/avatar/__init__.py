"""A trained avatar as the tools that use it see it: the avatar (body model, deformer,
Gaussians), the run folder it is loaded from (config and checkpoints). Training, eval,
export and the viewer all build on this package; it never imports any of them."""
