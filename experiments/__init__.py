"""Experiments: the paper end to end."""
