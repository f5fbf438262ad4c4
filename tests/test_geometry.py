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


def test_matrix_to_quaternion_inverts_quaternion_to_matrix():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        back = g.matrix_to_quat_wxyz(g.quat_wxyz_to_matrix(q))
        np.testing.assert_allclose(back * np.sign(back[0] * q[0]), q, atol=1e-12)  # q and -q: one rotation
    # scalar first: a rotation of 90 degrees about z is (cos 45, 0, 0, sin 45)
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    np.testing.assert_allclose(np.abs(g.matrix_to_quat_wxyz(Rz)), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    assert np.isnan(g.matrix_to_quat_wxyz(np.full((3, 3), np.nan))).all()  # a failed pose writes NaNs


def test_skew_is_the_cross_product_and_se3_exp_the_rodrigues_rotation():
    from scipy.spatial.transform import Rotation

    v, w = np.array([0.3, -1.2, 0.5]), np.array([2.0, 0.1, -0.7])
    np.testing.assert_allclose(g.skew(v) @ w, np.cross(v, w))
    for phi in (np.array([0.2, -0.4, 0.9]), np.array([1e-10, 0.0, -2e-10])):  # both branches (Taylor below 1e-8)
        R, t = g.se3_exp(np.concatenate([[0.0, 0.0, 0.0], phi]))
        np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(t, 0.0)
    # a pure translation twist moves by rho; with a rotation, t = V rho (the left Jacobian of SO(3))
    R, t = g.se3_exp(np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(R, np.eye(3))
    np.testing.assert_allclose(t, [0.1, 0.2, 0.3])
    phi = np.array([0.0, 0.0, np.pi / 2])
    _, t = g.se3_exp(np.concatenate([[1.0, 0.0, 0.0], phi]))
    np.testing.assert_allclose(t, [2 / np.pi, 2 / np.pi, 0.0], atol=1e-12)  # V = I + (1-cos)/th^2 W + ...
