"""One module per ``avatarkit`` command; each that takes a config is a Hydra app."""
