"""Metrics and the evaluation of trained runs."""
