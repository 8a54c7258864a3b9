"""The 3D view: bound to loopback only, sharing removed (not just hidden), and the scene
follows a telemetry row (TCP, target, head marker through the calibration, force arrows)."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from support.net import free_port
from viser import _messages

from control.frames import make_transform, matrix_to_ur_pose, rotvec_to_matrix
from control.telemetry import TELEMETRY_DTYPE
from server.scene import FORCE_SCALE_M_PER_N, Scene3D, SceneGeometry, ShareRefused


def _external_ip() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # no packet is sent for UDP connect
            address = s.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


@pytest.fixture
def scene():
    view = Scene3D(free_port())
    yield view
    view.close()


def test_the_view_listens_on_loopback_only(scene):
    # A whole HTTP exchange, so that viser's server closes its side before the view stops
    # (a connection left half-open is an unclosed-socket warning in a later test).
    with socket.create_connection(("127.0.0.1", scene.port), timeout=5) as connection:
        connection.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        while connection.recv(65536):
            pass
    address = _external_ip()
    if address is not None:  # a machine with a non-loopback address: it must not answer there
        with pytest.raises(OSError):
            socket.create_connection((address, scene.port), timeout=1).close()


def test_sharing_is_removed_not_just_hidden(scene):
    handlers = scene.server._websock_server._incoming_handlers
    assert _messages.ShareUrlRequest not in handlers
    assert _messages.ShareUrlDisconnect not in handlers
    with pytest.raises(ShareRefused, match="never shared"):
        scene.server.request_share_url()


def test_the_scene_follows_a_telemetry_row(scene):
    T_base_cam = make_transform(rotvec_to_matrix(np.array([0.0, 0.0, 0.3])), [1.0, 2.0, 0.5])
    scene.set_geometry(
        SceneGeometry(
            T_base_cam, np.zeros(3), np.array([0.09, 0.075, 0.085]), np.eye(3),
            np.array([0.0, 0.0, 0.025]), 0.1, np.zeros((6, 3)),
        )
    )  # fmt: skip
    row = np.zeros(1, TELEMETRY_DTYPE)[0]
    tcp = matrix_to_ur_pose(make_transform(np.diag([1.0, -1.0, -1.0]), [0.4, 0.1, 0.3]))
    row["tcp_pose"] = tcp
    row["target_pose"] = tcp + np.array([0.003, 0.0, 0.0, 0.0, 0.0, 0.0])
    row["wrench_meas"] = [0.0, 0.0, -10.0, 0.0, 0.0, 0.0]
    row["wrench_cmd"] = [0.0, 0.0, 12.0, 0.0, 0.0, 0.0]
    row["head_marker"] = [0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    scene.update(row)
    np.testing.assert_allclose(scene._tcp.position, [0.4, 0.1, 0.3])
    np.testing.assert_allclose(scene._target.position, [0.403, 0.1, 0.3])
    assert scene._target.visible
    expected = T_base_cam @ make_transform(np.eye(3), [0.1, 0.0, 0.0])
    np.testing.assert_allclose(scene._marker.position, expected[:3, 3], atol=1e-12)
    measured = scene._arrows["measured"].points[0]
    np.testing.assert_allclose(
        measured[1] - measured[0], [0, 0, -10 * FORCE_SCALE_M_PER_N], atol=1e-6
    )
    commanded = scene._arrows["commanded"].points[0]  # tool +z is base −z here
    np.testing.assert_allclose(
        commanded[1] - commanded[0], [0, 0, -12 * FORCE_SCALE_M_PER_N], atol=1e-6
    )
    arrow = scene._arrows["measured"]
    row["wrench_meas"] = [0.0, 0.0, -20.0, 0.0, 0.0, 0.0]
    scene.update(row)  # moved in place, not removed and added again (the browser rebuilds)
    assert scene._arrows["measured"] is arrow and arrow.visible
    np.testing.assert_allclose(
        arrow.points[0][1] - arrow.points[0][0], [0, 0, -20 * FORCE_SCALE_M_PER_N], atol=1e-6
    )
    row["wrench_meas"] = np.nan
    row["target_pose"] = np.nan
    scene.update(row)
    assert not scene._target.visible and not arrow.visible


def test_digitized_points_hang_from_the_marker_placed_by_the_calibration(scene):
    T_base_cam = make_transform(np.eye(3), [1.0, 0.0, 0.5])
    scene.set_calibration(T_base_cam)
    row = np.zeros(1, TELEMETRY_DTYPE)[0]
    row["tcp_pose"] = np.nan
    row["target_pose"] = np.nan
    row["head_marker"] = [0.2, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    scene.update(row)
    np.testing.assert_allclose(scene._marker.position, [1.2, 0.0, 0.5], atol=1e-12)
    scene.show_digitized(np.array([[0.0, 0.1, 0.0], [0.07, 0.0, -0.02]]))
    assert scene._digitized is not None
    # viser sends point clouds as float16: 0.1 mm is plenty for the view
    np.testing.assert_allclose(
        scene._digitized.points, [[0.0, 0.1, 0.0], [0.07, 0.0, -0.02]], atol=1e-4
    )
    scene.show_digitized(np.empty((0, 3)))
    assert scene._digitized is None
