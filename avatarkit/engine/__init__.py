"""Training machinery: composes components, runs the loop, saves checkpoints."""
