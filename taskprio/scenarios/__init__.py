"""Reproducible experiments: the papers' case studies and the built-in scenario files."""
