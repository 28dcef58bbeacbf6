"""Figures, metrics and the self-contained HTML report with a 3-D replay."""

from taskprio.report.metrics import SCHEMA, compute_metrics, validate_metrics

__all__ = ["SCHEMA", "compute_metrics", "validate_metrics"]
