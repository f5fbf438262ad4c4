import numpy as np

from sldstar import geometry as g


def test_project_and_bearings_agree():
    rng = np.random.default_rng(0)
    R, t = g.look_at([0.5, -1, 1.6], [2, 2, 1.0])
    K = g.intrinsics_matrix(500, 500, 320, 180)
    X = rng.uniform([1, 1, 0.5], [3, 3, 2], size=(50, 3))
    uv, z = g.project(X, R, t, K)
    assert np.all(z > 0)
    b = g.bearings(uv, K)
    expected = g.to_camera(X, R, t)
    assert np.max(g.angle_between_deg(b, expected)) < 1e-5
    uv_many, z_many = g.project_many(X, R[None], t[None], K[None])
    np.testing.assert_allclose(uv_many[0], uv)
    np.testing.assert_allclose(z_many[0], z)


def test_look_at_puts_target_on_optical_axis():
    R, t = g.look_at([1, 2, 3], [4, 6, 3])
    assert g.is_rotation(R)
    p = g.to_camera(np.array([[4.0, 6.0, 3.0]]), R, t)[0]
    np.testing.assert_allclose(p[:2], 0, atol=1e-12)
    assert np.isclose(p[2], 5.0)
    np.testing.assert_allclose(g.camera_center(R, t), [1, 2, 3])


def test_pose_error_known_perturbation():
    R, t = g.look_at([0, 0, 1.5], [1, 0, 1.5])
    angle = np.radians(3.0)
    dR = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    R2 = dR @ R
    C = g.camera_center(R, t) + np.array([0.03, 0.04, 0.0])
    t2 = -R2 @ C
    rot, trans = g.pose_error(R2, t2, R, t)
    assert np.isclose(rot, 3.0, atol=1e-9) and np.isclose(trans, 0.05, atol=1e-12)


def test_resize_rule_and_scaled_intrinsics():
    assert g.resized_size(1280, 720, 2) == (640, 352)
    assert g.resized_size(1280, 720, 1) == (1280, 704)
    assert g.resized_size(640, 360, 1) == (640, 352)
    K = g.scale_intrinsics(g.intrinsics_matrix(1000, 1000, 640, 360), 0.5, 352 / 720)
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], [500, 1000 * 352 / 720, 320, 176])


def test_quaternion_matches_rotation():
    R = g.quat_wxyz_to_matrix([1, 0.05, -0.02, 0.01])
    assert g.is_rotation(R)
    np.testing.assert_allclose(g.quat_wxyz_to_matrix([1, 0, 0, 0]), np.eye(3))
