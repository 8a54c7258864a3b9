"""Frames: SE(3) algebra, UR pose vectors, wxyz quaternions, slerp and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation
from support.strategies import finite_1, finite_10, transforms, unit_quats, vec3_10

from control import frames
from control.errors import InvalidInput, InvalidTransform

angles = st.floats(0.0, math.pi, allow_nan=False)
nonzero_vectors = arrays(np.float64, 3, elements=finite_1).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


def random_transform(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    return frames.make_transform(frames.rotvec_to_matrix(rotvec), translation)


# ----------------------------------------------------------------------------- SE(3)


@given(transforms(vec3_10))
def test_invert_composes_to_identity_on_both_sides(T):
    np.testing.assert_allclose(T @ frames.invert(T), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(frames.invert(T) @ T, np.eye(4), atol=1e-12)


@given(transforms(vec3_10), transforms(vec3_10), vec3_10)
def test_compose_maps_points_through_the_chain(T_a_b, T_b_c, p_c):
    p_a = frames.transform_point(frames.compose(T_a_b, T_b_c), p_c)
    expected = frames.transform_point(T_a_b, frames.transform_point(T_b_c, p_c))
    np.testing.assert_allclose(p_a, expected, atol=1e-9)


def test_compose_is_ordered_left_to_right():
    T_base_cam = frames.make_transform(np.eye(3), np.array([1.0, 0.0, 0.0]))
    T_cam_coil = frames.make_transform(
        frames.axis_angle_to_matrix([0, 0, 1], math.pi / 2), [0, 2.0, 0]
    )
    T_base_coil = frames.compose(T_base_cam, T_cam_coil)
    np.testing.assert_allclose(T_base_coil[:3, 3], [1.0, 2.0, 0.0])
    # The coil's x axis, expressed in the base, is the camera's y axis.
    np.testing.assert_allclose(T_base_coil[:3, 0], [0.0, 1.0, 0.0], atol=1e-15)


def test_compose_needs_an_argument():
    with pytest.raises(InvalidInput, match="at least one"):
        frames.compose()


@given(transforms(vec3_10), arrays(np.float64, (5, 3), elements=finite_10))
def test_transform_points_matches_transform_point(T, points):
    batch = frames.transform_points(T, points)
    for row, point in zip(batch, points, strict=True):
        np.testing.assert_allclose(row, frames.transform_point(T, point), atol=1e-12)


# ----------------------------------------------------------------------------- validation


def test_validate_transform_accepts_a_rigid_transform_and_copies_it():
    T = random_transform(np.array([0.1, 0.2, 0.3]), np.array([0.4, 0.5, 0.6]))
    checked = frames.validate_transform(T)
    np.testing.assert_array_equal(checked, T)
    checked[0, 3] = 99.0
    assert T[0, 3] == 0.4


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.full((4, 4), np.nan), "finite"),
        (np.eye(3), r"shape \(4, 4\)"),
        (np.diag([1.0, 1.0, 1.0, 2.0]), "bottom row"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "det"),
        ([["a"] * 4] * 4, "real numbers"),
    ],
)
def test_validate_transform_rejects_with_a_message(matrix, message):
    with pytest.raises(InvalidTransform, match=message):
        frames.validate_transform(matrix, "T_cam_marker")


def test_validate_transform_names_the_argument():
    with pytest.raises(InvalidTransform, match="T_cam_marker"):
        frames.validate_transform(np.zeros((4, 4)), "T_cam_marker")


def test_validate_rotation_rejects_a_reflection():
    with pytest.raises(InvalidTransform, match=r"det \+1"):
        frames.validate_rotation(np.diag([-1.0, 1.0, 1.0]))


def test_validate_rotation_tolerance_is_respected():
    R = frames.rotvec_to_matrix(np.array([0.3, -0.2, 0.1]))
    slightly_off = R * (1 + 1e-8)
    frames.validate_rotation(slightly_off)
    with pytest.raises(InvalidTransform):
        frames.validate_rotation(R * (1 + 1e-4))


@given(arrays(np.float64, (3, 3), elements=st.floats(-1, 1)))
def test_orthonormalize_returns_a_proper_rotation_or_refuses(matrix):
    if np.linalg.svd(matrix, compute_uv=False)[1] < 1e-6:
        return
    R = frames.orthonormalize(matrix)
    frames.validate_rotation(R, tol=1e-9)


def test_orthonormalize_keeps_a_rotation_and_rejects_rank_deficient():
    R = frames.rotvec_to_matrix(np.array([1.0, 2.0, -0.5]))
    np.testing.assert_allclose(frames.orthonormalize(R), R, atol=1e-12)
    with pytest.raises(InvalidInput, match="rank-deficient"):
        frames.orthonormalize(np.zeros((3, 3)))


# ----------------------------------------------------------------------------- rotations


@given(vec3_10)
def test_rotvec_to_matrix_matches_scipy(rotvec):
    np.testing.assert_allclose(
        frames.rotvec_to_matrix(rotvec), Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-12
    )


@given(nonzero_vectors, angles)
def test_matrix_to_rotvec_inverts_rodrigues_for_angles_up_to_pi(axis, angle):
    rotvec = axis / np.linalg.norm(axis) * angle
    R = frames.rotvec_to_matrix(rotvec)
    recovered = frames.matrix_to_rotvec(R)
    # Same rotation, angle in [0, π].
    np.testing.assert_allclose(frames.rotvec_to_matrix(recovered), R, atol=1e-9)
    assert np.linalg.norm(recovered) <= math.pi + 1e-12
    if angle < math.pi - 1e-6:
        np.testing.assert_allclose(recovered, rotvec, atol=1e-8)


def test_tiny_rotations_keep_full_relative_precision():
    rotvec = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(
        frames.matrix_to_rotvec(frames.rotvec_to_matrix(rotvec)), rotvec, rtol=1e-6
    )


def test_half_turn_about_z_has_angle_pi():
    R = np.diag([-1.0, -1.0, 1.0])
    rotvec = frames.matrix_to_rotvec(R)
    assert math.isclose(np.linalg.norm(rotvec), math.pi, rel_tol=1e-12)
    np.testing.assert_allclose(np.abs(rotvec), [0, 0, math.pi], atol=1e-12)


@given(unit_quats, unit_quats)
def test_rotation_angle_between_is_the_geodesic_distance(q_a, q_b):
    R_a, R_b = frames.quat_to_matrix(q_a), frames.quat_to_matrix(q_b)
    expected = (Rotation.from_matrix(R_a).inv() * Rotation.from_matrix(R_b)).magnitude()
    assert math.isclose(frames.rotation_angle_between(R_a, R_b), expected, abs_tol=1e-7)


@given(nonzero_vectors, nonzero_vectors)
def test_rotation_aligning_maps_a_onto_b(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    R = frames.rotation_aligning(a, b)
    frames.validate_rotation(R, tol=1e-9)
    np.testing.assert_allclose(R @ a, b, atol=1e-9)
    # It is the smallest such rotation: its angle equals the angle between a and b.
    assert math.isclose(frames.rotation_angle(R), math.acos(np.clip(a @ b, -1, 1)), abs_tol=1e-6)


@pytest.mark.parametrize("delta", [0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3])
@pytest.mark.parametrize("seed", range(20))
def test_rotation_aligning_is_exact_near_antiparallel(delta, seed):
    rng = np.random.default_rng(seed)
    a = frames.quat_to_matrix(rng.normal(size=4))[:, 0]
    side = frames.rotation_with_z_axis(a, rng.normal(size=3))[:, 0]
    b = -(math.cos(delta) * a + math.sin(delta) * side)
    R = frames.rotation_aligning(a, b)
    np.testing.assert_allclose(R @ a, b, atol=3e-15)
    frames.validate_rotation(R, tol=1e-12)


def test_rotation_aligning_handles_antiparallel_vectors():
    a = np.array([0.0, 0.0, 1.0])
    R = frames.rotation_aligning(a, -a)
    np.testing.assert_allclose(R @ a, -a, atol=1e-12)
    frames.validate_rotation(R)


@given(nonzero_vectors, vec3_10)
def test_rotation_with_z_axis_is_proper_and_keeps_z(z, hint):
    R = frames.rotation_with_z_axis(z, hint)
    frames.validate_rotation(R, tol=1e-9)
    np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z), atol=1e-12)


@pytest.mark.parametrize("offset", [2e-6, 1e-5, 1e-3])
def test_rotation_with_z_axis_is_orthonormal_for_a_hint_nearly_along_z(offset):
    z = np.array([0.0, -offset, -1.0])
    R = frames.rotation_with_z_axis(z, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z), atol=1e-15)


def test_rotation_with_z_axis_follows_the_x_hint():
    R = frames.rotation_with_z_axis(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.3]))
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)


@given(vec3_10, vec3_10)
def test_cross_matches_numpy_and_skew(a, b):
    np.testing.assert_allclose(frames.cross(a, b), np.cross(a, b), atol=1e-9)
    np.testing.assert_allclose(frames.skew(a) @ b, np.cross(a, b), atol=1e-9)


def test_axis_angle_rejects_a_zero_axis():
    with pytest.raises(InvalidInput, match="non-zero"):
        frames.axis_angle_to_matrix(np.zeros(3), 1.0)


# ----------------------------------------------------------------------------- UR pose vectors


def test_ur_pose_hand_value():
    T = frames.ur_pose_to_matrix([0.1, -0.2, 0.3, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


@given(transforms(vec3_10))
def test_ur_pose_round_trip(T):
    np.testing.assert_allclose(frames.ur_pose_to_matrix(frames.matrix_to_ur_pose(T)), T, atol=1e-9)


@pytest.mark.parametrize("bad", [[0.0] * 5, [0.0, 0, 0, 0, 0, float("nan")], "abc"])
def test_ur_pose_rejects_bad_vectors(bad):
    with pytest.raises(InvalidInput):
        frames.ur_pose_to_matrix(bad)


# ----------------------------------------------------------------------------- quaternions


@given(unit_quats)
def test_quaternion_matrix_round_trip_with_w_non_negative(q):
    R = frames.quat_to_matrix(q)
    np.testing.assert_allclose(R, Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)
    back = frames.quat_from_matrix(R)
    assert back[0] >= 0.0
    expected = q if q[0] >= 0 else -q
    if abs(q[0]) < 1e-6:  # a half turn: q and -q both have w = 0
        expected = expected if expected @ back > 0 else -expected
    np.testing.assert_allclose(back, expected, atol=1e-9)


@given(unit_quats, unit_quats)
def test_quat_multiply_composes_like_matrices(q_a, q_b):
    product = frames.quat_to_matrix(frames.quat_multiply(q_a, q_b))
    np.testing.assert_allclose(
        product, frames.quat_to_matrix(q_a) @ frames.quat_to_matrix(q_b), atol=1e-12
    )


@given(unit_quats)
def test_conjugate_is_the_inverse(q):
    identity = frames.quat_multiply(q, frames.quat_conjugate(q))
    np.testing.assert_allclose(identity, [1, 0, 0, 0], atol=1e-12)


def test_validate_quaternion():
    np.testing.assert_allclose(frames.validate_quaternion([1, 0, 0, 0]), [1, 0, 0, 0])
    with pytest.raises(InvalidTransform, match="unit norm"):
        frames.validate_quaternion([1, 1, 0, 0])
    with pytest.raises(InvalidTransform, match="finite"):
        frames.validate_quaternion([np.nan, 0, 0, 0])


# ----------------------------------------------------------------------------- slerp


@given(unit_quats, unit_quats)
def test_slerp_endpoints_are_exact(q0, q1):
    R1 = frames.quat_to_matrix(q1)
    np.testing.assert_allclose(
        frames.quat_to_matrix(frames.slerp(q0, q1, 0.0)), frames.quat_to_matrix(q0), atol=1e-9
    )
    np.testing.assert_allclose(frames.quat_to_matrix(frames.slerp(q0, q1, 1.0)), R1, atol=1e-9)


@settings(max_examples=50)
@given(unit_quats, unit_quats, st.floats(0.0, 1.0))
def test_slerp_moves_at_constant_angular_speed_on_the_shorter_arc(q0, q1, s):
    R0, R1 = frames.quat_to_matrix(q0), frames.quat_to_matrix(q1)
    total = frames.rotation_angle_between(R0, R1)
    Rs = frames.quat_to_matrix(frames.slerp(q0, q1, s))
    assert total <= math.pi + 1e-9
    assert math.isclose(frames.rotation_angle_between(R0, Rs), s * total, abs_tol=1e-6)
    assert math.isclose(frames.rotation_angle_between(Rs, R1), (1 - s) * total, abs_tol=1e-6)


def test_slerp_matches_scipy_halfway():
    q0 = frames.quat_from_matrix(frames.rotvec_to_matrix(np.array([0.2, 0.0, 0.0])))
    q1 = frames.quat_from_matrix(frames.rotvec_to_matrix(np.array([0.0, 1.2, 0.3])))
    from scipy.spatial.transform import Slerp

    key = Rotation.from_quat(np.array([q0, q1]), scalar_first=True)
    expected = Slerp([0.0, 1.0], key)([0.5]).as_matrix()[0]
    np.testing.assert_allclose(
        frames.slerp_rotation(frames.quat_to_matrix(q0), frames.quat_to_matrix(q1), 0.5),
        expected,
        atol=1e-12,
    )


@pytest.mark.parametrize("fraction", [-0.1, 1.1, float("nan")])
def test_slerp_rejects_fraction_outside_unit_interval(fraction):
    with pytest.raises(InvalidInput, match=r"\[0, 1\]"):
        frames.slerp(np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0]), fraction)


@given(transforms(vec3_10))
def test_ur_pose_to_matrix_equals_rotation_and_translation_bit_for_bit(T):
    pose = frames.matrix_to_ur_pose(T)
    expected = frames.make_transform(frames.rotvec_to_matrix(pose[3:]), pose[:3])
    np.testing.assert_array_equal(frames.ur_pose_to_matrix(pose), expected)
