"""Boundary checks shared by the public functions: shapes and finiteness."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio.errors import TaskprioError


def real_array(value: ArrayLike, name: str, what: str) -> NDArray[np.float64]:
    """``value`` as a float array; ragged, non-numeric or complex input raises naming ``name``."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as e:  # ragged nested sequences
        raise TaskprioError(f"{name} must be a real {what}: {e}") from e
    if np.iscomplexobj(raw):
        raise TaskprioError(f"{name} must be a real {what}, got complex entries")
    try:
        return np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"{name} must be a real {what}: {e}") from e


def as_matrix(value: ArrayLike, name: str, *, cols: int | None = None) -> NDArray[np.float64]:
    """Return ``value`` as a finite 2-D float array, or raise naming ``name``."""
    a = real_array(value, name, "matrix")
    if a.ndim != 2:
        raise TaskprioError(f"{name} must be 2-D, got shape {a.shape}")
    if cols is not None and a.shape[1] != cols:
        raise TaskprioError(f"{name} must have {cols} columns, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise TaskprioError(f"{name} contains NaN or infinite entries")
    return a


def as_vector(value: ArrayLike, name: str, *, size: int | None = None) -> NDArray[np.float64]:
    """Return ``value`` as a finite 1-D float array of length ``size``, or raise naming ``name``.

    A finite float64 vector of the right length is returned as it is (the per-tick case).
    """
    if (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and value.ndim == 1
        and (size is None or value.shape[0] == size)
        and math.isfinite(value.dot(value))  # NaN, inf (or overflow: then the full check)
    ):
        return value
    a = real_array(value, name, "vector")
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise TaskprioError(f"{name} must be 1-D, got shape {a.shape}")
    if size is not None and a.shape[0] != size:
        raise TaskprioError(f"{name} must have length {size}, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise TaskprioError(f"{name} contains NaN or infinite entries")
    return a


def as_spd(value: ArrayLike, name: str, *, size: int) -> NDArray[np.float64]:
    """Return the lower Cholesky factor L (W = L L^T) of a symmetric positive definite matrix."""
    w = as_matrix(value, name, cols=size)
    if w.shape[0] != size:
        raise TaskprioError(f"{name} must be {size} x {size}, got shape {w.shape}")
    if size == 0:
        return np.zeros((0, 0))
    scale = max(float(np.max(np.abs(w))), np.finfo(float).tiny)
    if np.max(np.abs(w - w.T)) > 1e-9 * scale:
        raise TaskprioError(f"{name} must be symmetric")
    try:
        return np.asarray(np.linalg.cholesky(0.5 * (w + w.T)), dtype=np.float64)
    except np.linalg.LinAlgError as e:
        raise TaskprioError(f"{name} must be positive definite") from e


def positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float if it is finite and > 0 (or >= 0), else raise naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"{name} must be a real number, got {value!r}") from e
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise TaskprioError(f"{name} must be finite and {bound}, got {value!r}")
    return v
