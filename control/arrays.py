"""Array type aliases and the boundary checks every control module uses.

Inside ``control/`` all arrays are ``float64`` numpy arrays in SI units. Public functions call
these helpers once on their inputs; they return a fresh ``float64`` array (never a view of the
caller's data) or raise :class:`~control.errors.InvalidInput` naming the argument.
"""

from __future__ import annotations

import math
from typing import TypeAlias

import numpy as np
import numpy.typing as npt

from control.errors import InvalidInput

FloatArray: TypeAlias = npt.NDArray[np.float64]
"""A float64 numpy array; the docstring of each use states its shape, frame and unit."""

Vec3: TypeAlias = FloatArray
"""Shape (3,)."""

Points: TypeAlias = FloatArray
"""Shape (N, 3)."""

Matrix3: TypeAlias = FloatArray
"""Shape (3, 3)."""

Transform: TypeAlias = FloatArray
"""Shape (4, 4), homogeneous, bottom row [0, 0, 0, 1]."""

ArrayLike: TypeAlias = npt.ArrayLike


def as_array(value: ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    """Convert ``value`` to a finite float64 array of the given shape.

    Args:
        value: anything numpy can turn into an array of real numbers.
        shape: the required shape; ``None`` in a position accepts any length there.
        name: the argument's name, used in the error message.

    Raises:
        InvalidInput: the value is not numeric, has another shape, or holds NaN or inf.
    """
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{name} must be an array of real numbers: {exc}") from None
    if array.shape != shape and (
        array.ndim != len(shape)
        or any(n is not None and n != actual for n, actual in zip(shape, array.shape, strict=True))
    ):
        wanted = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
        raise InvalidInput(f"{name} must have shape {wanted}, got {array.shape}")
    if not all_finite(array):
        raise InvalidInput(f"{name} must be finite, got NaN or inf in {array.tolist()}")
    return array


def all_finite(array: FloatArray) -> bool:
    """Every element is finite (no NaN, no inf).

    A NaN or inf makes the sum non-finite; a finite array's sum can only overflow for huge
    values, which the element-wise test then clears. One reduction instead of two on the
    500 Hz paths.
    """
    return math.isfinite(float(array.sum())) or bool(np.all(np.isfinite(array)))


def as_vec3(value: ArrayLike, name: str) -> Vec3:
    """A finite 3-vector, shape (3,)."""
    return as_array(value, (3,), name)


def as_points(value: ArrayLike, name: str, min_count: int = 1) -> Points:
    """A finite (N, 3) point array with N >= ``min_count``."""
    points = as_array(value, (None, 3), name)
    if points.shape[0] < min_count:
        raise InvalidInput(f"{name} needs at least {min_count} points, got {points.shape[0]}")
    return points


def as_unit(value: ArrayLike, name: str, eps: float = 1e-9) -> Vec3:
    """A finite 3-vector normalised to unit length; a (near-)zero vector is an error."""
    vector = as_vec3(value, name)
    norm = float(np.linalg.norm(vector))
    if norm < eps:
        raise InvalidInput(f"{name} must be a non-zero direction, got {vector.tolist()}")
    return vector / norm


def as_float(
    value: float,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """A finite real number within optional bounds (closed unless ``*_open``).

    Raises:
        InvalidInput: not a real number, NaN/inf, or outside the bounds (the message gives
            the allowed interval).
    """
    if isinstance(value, bool):
        raise InvalidInput(f"{name} must be a real number, got a bool")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(number):
        raise InvalidInput(f"{name} must be finite, got {number}")
    too_low = low is not None and (number <= low if low_open else number < low)
    too_high = high is not None and (number >= high if high_open else number > high)
    if too_low or too_high:
        left = "(" if low_open else "["
        right = ")" if high_open else "]"
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise InvalidInput(f"{name} must be in {left}{lo}, {hi}{right}, got {number:g}")
    return number


def as_interval(value: tuple[float, float], name: str) -> tuple[float, float]:
    """Validated ``(low, high)`` bounds [SI] with ``0 <= low < high``, as floats.

    Raises:
        InvalidInput: not a pair, not finite, negative, or not ``low < high`` (the message
            names ``name``).
    """
    try:
        low_value, high_value = value
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be a pair (low, high), got {value!r}") from None
    low = as_float(low_value, name, low=0.0)
    high = as_float(high_value, name, low=0.0)
    if not low < high:
        raise InvalidInput(f"{name} must be (low, high) with 0 <= low < high, got {value}")
    return low, high


def as_positive(value: float, name: str) -> float:
    """A finite number > 0."""
    return as_float(value, name, low=0.0, low_open=True)


def int_field(params: object, name: str, *, low: int, high: int | None = None) -> int:
    """Validate the integer attribute ``name`` of a frozen dataclass (``__post_init__``).

    A bool, a float (even ``3.0``), NaN or anything outside ``[low, high]`` (``high`` None: no
    upper bound) is refused; the error names ``ClassName.field`` and the allowed range.

    Raises:
        InvalidInput: not an int in range.
    """
    value = getattr(params, name)
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or value < low
        or (high is not None and value > high)
    ):
        allowed = f"an int >= {low}" if high is None else f"an int in [{low}, {high}]"
        raise InvalidInput(f"{type(params).__name__}.{name} must be {allowed}, got {value!r}")
    object.__setattr__(params, name, int(value))
    return int(value)


def float_field(
    params: object,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Validate the attribute ``name`` of a frozen parameter dataclass and store it as a float.

    Meant for ``__post_init__``: checks the value with :func:`as_float` (the error names
    ``ClassName.field``) and writes the converted float back, so that ``"0.1"`` or ``1`` given
    by a caller is stored as ``0.1`` / ``1.0``.
    """
    value = as_float(
        getattr(params, name),
        f"{type(params).__name__}.{name}",
        low=low,
        high=high,
        low_open=low_open,
        high_open=high_open,
    )
    object.__setattr__(params, name, value)
    return value
