"""Rigid-body frames: SE(3) transforms, UR pose vectors, wxyz quaternions, slerp, validation.

Conventions (SPEC §1, docs/architecture.md "Naming"):

* A transform ``T_a_b`` (shape (4, 4), metres) is the pose of frame ``b`` expressed in frame
  ``a``: it maps coordinates in ``b`` to coordinates in ``a``, so
  ``T_base_cam @ T_cam_coil -> T_base_coil`` and a wrong composition looks wrong. The paper's
  ``ᵇTᶜ`` is ``T_base_cam``.
* A UR pose vector ``ur_pose`` is ``[x, y, z, rx, ry, rz]``: position in metres and a rotation
  vector (axis times angle, radians), as ur_rtde's ``getActualTCPPose`` returns it.
* Quaternions are ``[w, x, y, z]`` (scalar first, Hamilton product, unit norm). Functions that
  return one give the representative with ``w >= 0``.

The composition helpers (:func:`compose`, :func:`invert`, :func:`transform_points`) trust their
inputs, as they run inside the 500 Hz loop; data from outside (the robot, the tracker, a file,
the API) goes through :func:`validate_transform` / :func:`validate_rotation` once, at the
boundary, and those raise :class:`~control.errors.InvalidTransform` with what is wrong.
"""

from __future__ import annotations

import math

import numpy as np

from control.arrays import ArrayLike, FloatArray, Matrix3, Points, Transform, Vec3, as_array
from control.errors import InvalidInput, InvalidTransform

DEFAULT_TOLERANCE = 1e-6
"""Largest allowed |RᵀR − I| element and |det R − 1| for a rotation to count as valid."""

_SMALL_ANGLE = 1e-4
"""Below this angle [rad] the Rodrigues and log formulas switch to their Taylor series."""


# --------------------------------------------------------------------------- validation


def validate_rotation(
    rotation: ArrayLike, name: str = "rotation", tol: float = DEFAULT_TOLERANCE
) -> Matrix3:
    """Check that ``rotation`` is a finite proper rotation matrix and return a float64 copy.

    Args:
        rotation: shape (3, 3).
        name: argument name for the error message.
        tol: largest allowed element of ``|RᵀR − I|`` and of ``|det R − 1|``.

    Raises:
        InvalidTransform: wrong shape, NaN/inf, not orthonormal, or a reflection (det −1).
    """
    try:
        matrix = as_array(rotation, (3, 3), name)
    except InvalidInput as exc:
        raise InvalidTransform(str(exc)) from None
    gram = matrix.T @ matrix
    gram.flat[::4] -= 1.0  # RᵀR − I
    deviation = float(np.abs(gram).max())
    if deviation > tol:
        raise InvalidTransform(
            f"{name} is not orthonormal: max |RᵀR − I| = {deviation:.3g} exceeds {tol:g}"
        )
    (a, b, c), (d, e, f), (g, h, i) = matrix.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if abs(det - 1.0) > tol:
        raise InvalidTransform(f"{name} must have det +1 (a proper rotation), got {det:.6g}")
    return matrix


def validate_transform(
    transform: ArrayLike, name: str = "transform", tol: float = DEFAULT_TOLERANCE
) -> Transform:
    """Check that ``transform`` is a finite rigid homogeneous transform; return a float64 copy.

    Args:
        transform: shape (4, 4); rotation block orthonormal with det +1, bottom row
            ``[0, 0, 0, 1]``; translation in metres.
        name: argument name for the error message.
        tol: tolerance for the rotation block and the bottom row.

    Raises:
        InvalidTransform: with what is wrong.
    """
    try:
        matrix = as_array(transform, (4, 4), name)
    except InvalidInput as exc:
        raise InvalidTransform(str(exc)) from None
    b0, b1, b2, b3 = matrix[3].tolist()
    if max(abs(b0), abs(b1), abs(b2), abs(b3 - 1.0)) > tol:
        raise InvalidTransform(f"{name} bottom row must be [0, 0, 0, 1], got {[b0, b1, b2, b3]}")
    validate_rotation(matrix[:3, :3], f"{name} rotation block", tol)
    matrix[3] = (0.0, 0.0, 0.0, 1.0)
    return matrix


def orthonormalize(matrix: ArrayLike, name: str = "matrix") -> Matrix3:
    """The proper rotation nearest to ``matrix`` in the Frobenius norm (SVD projection).

    Used to clean up averaged or accumulated rotations. Shape (3, 3) in, (3, 3) out.

    Raises:
        InvalidInput: ``matrix`` is not a finite 3×3 array, or it is rank-deficient so that
            no nearest rotation is defined.
    """
    m = as_array(matrix, (3, 3), name)
    u, singular, vt = np.linalg.svd(m)
    if singular[1] < 1e-12 * max(float(singular[0]), 1.0):
        raise InvalidInput(f"{name} is rank-deficient; no nearest rotation is defined")
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    result: Matrix3 = u @ np.diag([1.0, 1.0, d]) @ vt
    return result


# --------------------------------------------------------------------------- SE(3)


def make_transform(rotation: Matrix3, translation: Vec3) -> Transform:
    """Homogeneous transform from a (3, 3) rotation and a (3,) translation [m]."""
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def invert(transform: Transform) -> Transform:
    """Inverse of a rigid transform: ``T_b_a`` from ``T_a_b`` (uses Rᵀ, not a general inverse)."""
    rotation_t = transform[:3, :3].T
    inverse = np.eye(4)
    inverse[:3, :3] = rotation_t
    inverse[:3, 3] = -rotation_t @ transform[:3, 3]
    return inverse


def compose(*transforms: Transform) -> Transform:
    """Product left to right: ``compose(T_a_b, T_b_c, T_c_d) -> T_a_d``."""
    if not transforms:
        raise InvalidInput("compose needs at least one transform")
    result = np.array(transforms[0], dtype=np.float64)
    for transform in transforms[1:]:
        result = result @ transform
    return result


def transform_point(transform: Transform, point: Vec3) -> Vec3:
    """Map one point [m], shape (3,), from frame b to frame a with ``T_a_b``."""
    result: Vec3 = transform[:3, :3] @ point + transform[:3, 3]
    return result


def transform_points(transform: Transform, points: Points) -> Points:
    """Map points [m], shape (N, 3), from frame b to frame a with ``T_a_b``."""
    result: Points = points @ transform[:3, :3].T + transform[:3, 3]
    return result


def translation_distance(t_a: Transform, t_b: Transform) -> float:
    """Distance [m] between the origins of two transforms expressed in the same frame."""
    return float(np.linalg.norm(t_a[:3, 3] - t_b[:3, 3]))


# --------------------------------------------------------------------------- so(3)


def skew(vector: Vec3) -> Matrix3:
    """The cross-product matrix ``[v]×`` with ``skew(a) @ b == a × b``; (3,) -> (3, 3)."""
    x, y, z = float(vector[0]), float(vector[1]), float(vector[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross(a: Vec3, b: Vec3) -> Vec3:
    """3-vector cross product written out (``np.cross`` costs ~20 µs; this runs at 500 Hz)."""
    return np.array(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def rotvec_to_matrix(rotvec: Vec3) -> Matrix3:
    """Rotation matrix from a rotation vector (axis × angle [rad]); Rodrigues' formula.

    ``R = I + a [r]× + b [r]×²`` with ``a = sin θ / θ`` and ``b = (1 − cos θ) / θ²``, using their
    Taylor series for small θ so that the result is accurate at every angle. Written out in
    float arithmetic: it runs several times per 500 Hz cycle.
    """
    return np.array(_rodrigues(float(rotvec[0]), float(rotvec[1]), float(rotvec[2])))


def _rodrigues(x: float, y: float, z: float) -> list[list[float]]:
    """The rows of :func:`rotvec_to_matrix` of the rotation vector ``(x, y, z)`` as floats."""
    theta_sq = x * x + y * y + z * z
    theta = math.sqrt(theta_sq)
    if theta < _SMALL_ANGLE:
        a = 1.0 - theta_sq / 6.0
        b = 0.5 - theta_sq / 24.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta_sq
    # [r]×² = r rᵀ − θ² I, so the diagonal is 1 − b (θ² − r_i²).
    return [
        [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
    ]


def matrix_to_rotvec(rotation: Matrix3) -> Vec3:
    """Rotation vector (axis × angle, angle in [0, π]) of a rotation matrix.

    Computed through the unit quaternion, which stays well conditioned near 0 and near π (where
    ``arccos((tr R − 1) / 2)`` loses precision). At exactly π both ``±r`` are valid.
    """
    w, x, y, z = _quat_of(rotation)
    return _rotvec_of_quat(w, x, y, z)


def rotation_angle(rotation: Matrix3) -> float:
    """Angle [rad] in [0, π] of a rotation matrix."""
    q = quat_from_matrix(rotation)
    return 2.0 * math.atan2(float(np.linalg.norm(q[1:])), abs(float(q[0])))


def rotation_angle_between(rotation_a: Matrix3, rotation_b: Matrix3) -> float:
    """Angle [rad] in [0, π] of the relative rotation ``Rₐᵀ R_b`` (geodesic distance on SO(3))."""
    return rotation_angle(rotation_a.T @ rotation_b)


def axis_angle_to_matrix(axis: Vec3, angle: float) -> Matrix3:
    """Rotation by ``angle`` [rad] about ``axis`` (any non-zero length; it is normalised)."""
    unit = np.asarray(axis, dtype=np.float64)
    norm = float(np.linalg.norm(unit))
    if norm < 1e-12:
        raise InvalidInput("rotation axis must be non-zero")
    return rotvec_to_matrix(unit / norm * angle)


def rotation_aligning(a: Vec3, b: Vec3) -> Matrix3:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``.

    Rotation about ``n = a × b`` by ``atan2(‖n‖, a · b)``. Near antiparallel the direction of
    ``a × b`` is mostly rounding error (its length is ~δ, its error ~1e-16), and an axis error
    along ``a − b`` misplaces ``R a`` by the same angle; every axis that takes ``a`` to ``b``
    is perpendicular to ``a − b``, so that component is projected out first. What remains only
    enters multiplied by δ, and ``R a`` matches ``b`` to ~1e-15 at every angle. When ``a`` and
    ``b`` are exactly antiparallel the rotation is π about an axis perpendicular to ``a`` (not
    unique; one is chosen deterministically).
    """
    axis = cross(a, b)
    difference = a - b
    difference_sq = float(difference @ difference)
    if difference_sq > 0.0:
        axis = axis - (float(axis @ difference) / difference_sq) * difference
    sine = float(np.linalg.norm(axis))
    cosine = float(a @ b)
    if sine > 1e-15:
        return rotvec_to_matrix(axis / sine * math.atan2(sine, cosine))
    if cosine > 0.0:
        return np.eye(3)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return axis_angle_to_matrix(cross(a, helper), math.pi)


def rotation_with_z_axis(z_axis: Vec3, x_hint: Vec3) -> Matrix3:
    """Rotation whose third column is the unit ``z_axis`` and whose x axis is as close as
    possible to ``x_hint`` (its component orthogonal to z). If ``x_hint`` is (nearly) parallel
    to z, another perpendicular direction is chosen deterministically.

    Used to build coil orientations from a desired coil axis (tool +z points into the head).
    """
    z = z_axis / np.linalg.norm(z_axis)
    x = x_hint - float(x_hint @ z) * z
    if float(np.linalg.norm(x)) < 1e-6:
        fallback = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = fallback - float(fallback @ z) * z
    x = x / np.linalg.norm(x)
    # Re-orthogonalise: when x_hint is nearly parallel to z the subtraction above cancels and
    # x is perpendicular to z only to ~1e-16 / ‖x‖; y = z × x, then x = y × z is exact.
    y = cross(z, x)
    y = y / np.linalg.norm(y)
    x = cross(y, z)
    return np.column_stack((x, y, z))


# --------------------------------------------------------------------------- UR pose vectors


def ur_pose_to_matrix(ur_pose: ArrayLike, name: str = "ur_pose") -> Transform:
    """``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad) -> (4, 4) transform.

    Raises:
        InvalidInput: not 6 finite numbers.
    """
    pose = as_array(ur_pose, (6,), name)
    x, y, z, rx, ry, rz = pose.tolist()
    r0, r1, r2 = _rodrigues(rx, ry, rz)
    return np.array([[*r0, x], [*r1, y], [*r2, z], [0.0, 0.0, 0.0, 1.0]])


def matrix_to_ur_pose(transform: Transform) -> FloatArray:
    """(4, 4) transform -> ``[x, y, z, rx, ry, rz]`` with the rotation angle in [0, π]."""
    return np.concatenate((transform[:3, 3], matrix_to_rotvec(transform[:3, :3])))


# --------------------------------------------------------------------------- quaternions (wxyz)


def quat_from_matrix(rotation: Matrix3) -> FloatArray:
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of a rotation matrix (Shepperd's method:
    divides by the largest of the four candidate magnitudes, so it is accurate everywhere)."""
    return np.array(_quat_of(rotation))


def _quat_of(m: Matrix3) -> tuple[float, float, float, float]:
    """:func:`quat_from_matrix` as four floats (the 500 Hz paths use them directly)."""
    # One conversion of the nine elements (nine numpy scalar reads cost three times more).
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m[:3, :3].tolist()
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        norm = -norm
    return w / norm, x / norm, y / norm, z / norm


def quat_to_matrix(quat: FloatArray) -> Matrix3:
    """Rotation matrix of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def validate_quaternion(quat: ArrayLike, name: str = "quaternion", tol: float = 1e-6) -> FloatArray:
    """Check a ``[w, x, y, z]`` quaternion is finite and of unit norm within ``tol``.

    Raises:
        InvalidTransform: wrong shape, NaN/inf, or norm off by more than ``tol``.
    """
    try:
        q = as_array(quat, (4,), name)
    except InvalidInput as exc:
        raise InvalidTransform(str(exc)) from None
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > tol:
        raise InvalidTransform(f"{name} must have unit norm (within {tol:g}), got {norm:.6g}")
    result: FloatArray = q / norm
    return result


def quat_multiply(q_a: FloatArray, q_b: FloatArray) -> FloatArray:
    """Hamilton product ``q_a ⊗ q_b`` (rotation ``q_b`` first, then ``q_a``), wxyz."""
    w1, x1, y1, z1 = q_a
    w2, x2, y2, z2 = q_b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conjugate(quat: FloatArray) -> FloatArray:
    """Conjugate ``[w, −x, −y, −z]``: the inverse rotation of a unit quaternion."""
    return np.array([quat[0], -quat[1], -quat[2], -quat[3]])


def quat_to_rotvec(quat: FloatArray) -> Vec3:
    """Rotation vector (angle in [0, π]) of a unit quaternion ``[w, x, y, z]``."""
    return _rotvec_of_quat(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3]))


def _rotvec_of_quat(w: float, x: float, y: float, z: float) -> Vec3:
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vector_norm = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(vector_norm, w)
    # angle / sin(angle/2) -> 2 / w as the angle -> 0 (w -> 1).
    factor = 2.0 / w if angle < _SMALL_ANGLE else angle / vector_norm
    return np.array([factor * x, factor * y, factor * z])


def slerp(q_start: FloatArray, q_end: FloatArray, fraction: float) -> FloatArray:
    """Spherical linear interpolation of unit quaternions along the shorter arc.

    Args:
        q_start, q_end: unit quaternions ``[w, x, y, z]``.
        fraction: s in [0, 1]; 0 gives ``q_start``, 1 gives the end rotation.

    Returns:
        The unit quaternion at constant angular speed fraction ``s`` of the way, ``w >= 0``.

    Raises:
        InvalidInput: ``fraction`` outside [0, 1] or not finite.
    """
    if not (0.0 <= fraction <= 1.0):
        raise InvalidInput(f"slerp fraction must be in [0, 1], got {fraction}")
    q0 = np.asarray(q_start, dtype=np.float64)
    q1 = np.asarray(q_end, dtype=np.float64)
    dot = float(q0 @ q1)
    if dot < 0.0:  # q and −q are the same rotation: take the shorter way round.
        q1 = -q1
        dot = -dot
    if dot > 1.0 - 1e-12:
        q = q0 + fraction * (q1 - q0)
    else:
        omega = math.acos(min(dot, 1.0))
        sin_omega = math.sin(omega)
        q = (math.sin((1.0 - fraction) * omega) * q0 + math.sin(fraction * omega) * q1) / sin_omega
    q = q / np.linalg.norm(q)
    result: FloatArray = q if q[0] >= 0.0 else -q
    return result


def slerp_rotation(rotation_start: Matrix3, rotation_end: Matrix3, fraction: float) -> Matrix3:
    """Slerp between two rotation matrices (see :func:`slerp`); fraction in [0, 1]."""
    return quat_to_matrix(
        slerp(quat_from_matrix(rotation_start), quat_from_matrix(rotation_end), fraction)
    )
