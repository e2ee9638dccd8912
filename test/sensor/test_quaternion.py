"""imu_replay_node.sensor.quaternion against scipy.spatial.transform.Rotation.

Layouts: ours (w, x, y, z), scipy (x, y, z, w). Euler: ours (roll, pitch, yaw) with
R = Rz(yaw) Ry(pitch) Rx(roll), which is scipy's intrinsic "ZYX" returning [yaw, pitch, roll].
"""
from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_same_rotation, from_scipy, random_quaternions, to_scipy
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation, Slerp

from imu_replay_node.sensor import quaternion as quat

N = 500
HYPOTHESIS = settings(derandomize=True, database=None, deadline=None, max_examples=200)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def qs(rng) -> np.ndarray:
    return random_quaternions(rng, (N,))


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# -- products -----------------------------------------------------------------------------------------
def test_multiply_matches_scipy_composition(rng):
    a, b = random_quaternions(rng, (N,)), random_quaternions(rng, (N,))
    ab = quat.multiply(a, b)
    assert ab.shape == (N, 4)
    # scipy: (ra * rb) applies rb first, then ra, like our Hamilton product a * b
    assert_same_rotation(ab, from_scipy(to_scipy(a) * to_scipy(b)))
    np.testing.assert_allclose(np.linalg.norm(ab, axis=1), 1.0, atol=1e-14)


def test_multiply_is_the_hamilton_product():
    one, i, j, k = np.eye(4)
    np.testing.assert_array_equal(quat.multiply(i, j), k)
    np.testing.assert_array_equal(quat.multiply(j, k), i)
    np.testing.assert_array_equal(quat.multiply(k, i), j)
    np.testing.assert_array_equal(quat.multiply(j, i), -k)
    np.testing.assert_array_equal(quat.multiply(i, i), -one)
    # sign-exact (not only up to +-): bilinear in both factors
    a, b = np.array([0.5, 0.5, -0.5, 0.5]), np.array([0.0, 0.6, 0.0, 0.8])
    np.testing.assert_allclose(quat.multiply(-a, b), -quat.multiply(a, b), atol=0)


def test_multiply_applies_right_factor_first(rng):
    a, b = random_quaternions(rng, (N,)), random_quaternions(rng, (N,))
    v = rng.normal(size=(N, 3))
    np.testing.assert_allclose(quat.rotate(quat.multiply(a, b), v), quat.rotate(a, quat.rotate(b, v)), atol=1e-12)


def test_conjugate_is_the_inverse(qs):
    original = qs.copy()
    c = quat.conjugate(qs)
    np.testing.assert_array_equal(qs, original)  # input untouched
    np.testing.assert_array_equal(c[:, 0], qs[:, 0])
    np.testing.assert_array_equal(c[:, 1:], -qs[:, 1:])
    assert_same_rotation(c, from_scipy(to_scipy(qs).inv()))
    ident = quat.multiply(qs, c)
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (N, 1)), atol=1e-14)


# -- exp / log ---------------------------------------------------------------------------------------------
def test_exp_matches_scipy_from_rotvec(rng):
    v = rng.normal(size=(N, 3)) * rng.uniform(0.0, 3.0, (N, 1))
    q = quat.exp(v)
    assert q.shape == (N, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    assert_same_rotation(q, from_scipy(Rotation.from_rotvec(v)))


def test_log_matches_scipy_as_rotvec(qs):
    v = quat.log(qs)
    assert v.shape == (N, 3)
    np.testing.assert_allclose(v, to_scipy(qs).as_rotvec(), atol=1e-12)


def test_log_angle_is_in_zero_pi(rng, qs):
    # near-pi rotations (w ~ 0, either sign) as well as random ones
    axes = rng.normal(size=(N, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    eps = rng.uniform(-1e-9, 1e-9, (N, 1))
    near_pi = np.hstack([eps, axes * np.sqrt(1 - eps ** 2)])
    for q in (qs, near_pi, -near_pi):
        ang = np.linalg.norm(quat.log(q), axis=1)
        assert np.all(ang >= 0.0) and np.all(ang <= np.pi + 1e-12)
        np.testing.assert_allclose(ang, quat.angle(q), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(quat.log(near_pi), axis=1), np.pi, atol=1e-8)


def test_exp_log_round_trips(rng, qs):
    assert_same_rotation(quat.exp(quat.log(qs)), qs)
    v = rng.normal(size=(N, 3))
    v *= rng.uniform(0.0, np.pi - 1e-6, (N, 1)) / np.linalg.norm(v, axis=1, keepdims=True)
    np.testing.assert_allclose(quat.log(quat.exp(v)), v, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-3, 1e-6, 1e-8, 1e-9, 1e-12, 1e-15, 1e-300, 0.0])
def test_small_angle_exp_log(scale):
    v = np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 1.0]]) * scale
    q = quat.exp(v)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    # q = (cos(|v|/2), v/2 * sinc): to first order (1, v/2), with full relative precision
    np.testing.assert_allclose(q[:, 1:], 0.5 * v, rtol=1e-6, atol=0)
    np.testing.assert_allclose(q, from_scipy(Rotation.from_rotvec(v)), rtol=1e-12, atol=1e-300)
    back = quat.log(q)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(back, v, rtol=1e-12, atol=0)


def test_log_of_identity_and_of_pi_rotations():
    np.testing.assert_array_equal(quat.log(np.array([1.0, 0, 0, 0])), np.zeros(3))
    np.testing.assert_array_equal(quat.log(np.array([-1.0, 0, 0, 0])), np.zeros(3))
    for axis in np.eye(3):
        v = quat.log(np.r_[0.0, axis])
        np.testing.assert_allclose(np.abs(v), np.pi * axis, atol=1e-15)


# -- matrices ----------------------------------------------------------------------------------------------
def test_to_matrix_matches_scipy(qs):
    m = quat.to_matrix(qs)
    assert m.shape == (N, 3, 3)
    np.testing.assert_allclose(m, to_scipy(qs).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-13)


def test_from_matrix_matches_scipy_and_is_canonical(qs):
    r = to_scipy(qs)
    q = quat.from_matrix(r.as_matrix())
    assert q.shape == (N, 4)
    assert np.all(q[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    assert_same_rotation(q, qs)
    np.testing.assert_allclose(quat.to_matrix(q), r.as_matrix(), atol=1e-13)


def test_from_matrix_of_half_turns(rng):
    # trace = -1: the w branch degenerates, the other branches must take over
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes = np.vstack([np.eye(3), axes])
    m = Rotation.from_rotvec(np.pi * axes).as_matrix()
    q = quat.from_matrix(m)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(quat.to_matrix(q), m, atol=1e-12)
    np.testing.assert_allclose(np.abs(q[:, 0]), 0.0, atol=1e-8)


def test_vicon_matrix_rotates_body_to_world():
    # body x axis pointing to world y: 90 deg about world z
    r = _rz(np.pi / 2)
    q = quat.from_matrix(r)
    np.testing.assert_allclose(quat.rotate(q, [1.0, 0, 0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-15)


@given(arrays(np.float64, 4, elements=st.floats(-1.0, 1.0, allow_nan=False)))
@HYPOTHESIS
def test_from_matrix_inverts_to_matrix_property(raw):
    assume(np.linalg.norm(raw) > 1e-3)  # a zero quaternion is no rotation
    q = raw / np.linalg.norm(raw)
    back = quat.from_matrix(quat.to_matrix(q))
    assert back[0] >= 0.0
    np.testing.assert_allclose(np.linalg.norm(back), 1.0, atol=1e-14)
    assert abs(abs(float(np.dot(back, q))) - 1.0) < 1e-12  # back == +-q
    if abs(q[0]) > 1e-6:  # away from w = 0 the sign is fixed: back == canonical(q)
        np.testing.assert_allclose(back, quat.canonical(q), atol=1e-9)


@given(arrays(np.float64, 3, elements=st.floats(-3.1, 3.1, allow_nan=False)))
@HYPOTHESIS
def test_exp_log_property(v):
    if np.linalg.norm(v) >= np.pi - 1e-6:
        v = v * (np.pi - 1e-3) / np.linalg.norm(v)
    np.testing.assert_allclose(quat.log(quat.exp(v)), v, atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(quat.exp(v)), Rotation.from_rotvec(v).as_matrix(), atol=1e-13)


# -- Euler ZYX ----------------------------------------------------------------------------------------
def test_to_euler_matches_scipy_zyx(qs):
    rpy = quat.to_euler_zyx(qs)
    assert rpy.shape == (N, 3)
    ypr = to_scipy(qs).as_euler("ZYX")
    np.testing.assert_allclose(rpy, ypr[:, ::-1], atol=1e-9)
    assert np.all(np.abs(rpy[:, 1]) <= np.pi / 2) and np.all(np.abs(rpy[:, [0, 2]]) <= np.pi)


def test_from_euler_matches_scipy_and_explicit_product(rng):
    rpy = np.column_stack([rng.uniform(-np.pi, np.pi, N), rng.uniform(-1.5, 1.5, N), rng.uniform(-np.pi, np.pi, N)])
    q = quat.from_euler_zyx(rpy)
    assert q.shape == (N, 4)
    assert_same_rotation(q, from_scipy(Rotation.from_euler("ZYX", rpy[:, ::-1])))
    for k in range(0, N, 50):
        roll, pitch, yaw = rpy[k]
        np.testing.assert_allclose(quat.to_matrix(q[k]), _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-14)
    np.testing.assert_allclose(quat.to_euler_zyx(q), rpy, atol=1e-9)


def test_euler_axes_and_signs():
    roll, pitch, yaw = 0.3, -0.2, 1.1
    np.testing.assert_allclose(quat.to_euler_zyx(quat.exp([roll, 0, 0])), [roll, 0, 0], atol=1e-15)
    np.testing.assert_allclose(quat.to_euler_zyx(quat.exp([0, pitch, 0])), [0, pitch, 0], atol=1e-15)
    np.testing.assert_allclose(quat.to_euler_zyx(quat.exp([0, 0, yaw])), [0, 0, yaw], atol=1e-15)


@pytest.mark.parametrize("pitch", [np.pi / 2 - 1e-6, -np.pi / 2 + 1e-6, np.pi / 2 - 1e-3, -np.pi / 2 + 1e-3])
def test_euler_near_gimbal_lock_reproduces_the_rotation(pitch):
    q = quat.from_euler_zyx([0.4, pitch, -0.3])
    rpy = quat.to_euler_zyx(q)
    assert np.all(np.isfinite(rpy))
    np.testing.assert_allclose(rpy[1], pitch, atol=1e-7)
    assert quat.angle(quat.multiply(quat.conjugate(q), quat.from_euler_zyx(rpy))) < 1e-7


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_euler_at_exact_gimbal_lock_reproduces_the_rotation(pitch):
    q = quat.from_euler_zyx([0.4, pitch, -0.3])
    rpy = quat.to_euler_zyx(q)
    assert np.all(np.isfinite(rpy))
    # only the combination is defined; it must still reproduce the rotation (scipy does, with yaw set 0)
    assert np.degrees(quat.angle(quat.multiply(quat.conjugate(q), quat.from_euler_zyx(rpy)))) < 1e-3


# -- q ~ -q ---------------------------------------------------------------------------------------
def test_q_and_minus_q_are_the_same_rotation(rng, qs):
    np.testing.assert_allclose(quat.to_matrix(-qs), quat.to_matrix(qs), atol=0)
    np.testing.assert_allclose(quat.log(-qs), quat.log(qs), atol=1e-15)
    np.testing.assert_allclose(quat.to_euler_zyx(-qs), quat.to_euler_zyx(qs), atol=1e-15)
    np.testing.assert_allclose(quat.angle(-qs), quat.angle(qs), atol=0)
    v = rng.normal(size=(N, 3))
    np.testing.assert_allclose(quat.rotate(-qs, v), quat.rotate(qs, v), atol=1e-14)
    np.testing.assert_array_equal(quat.canonical(-qs), quat.canonical(qs))
    assert np.all(quat.canonical(qs)[:, 0] >= 0)


# -- rotate ----------------------------------------------------------------------------------------
def test_rotate_matches_scipy_apply(rng, qs):
    v = rng.normal(size=(N, 3))
    out = quat.rotate(qs, v)
    np.testing.assert_allclose(out, to_scipy(qs).apply(v), atol=1e-13)
    np.testing.assert_allclose(out, np.einsum("nij,nj->ni", quat.to_matrix(qs), v), atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(v, axis=1), rtol=1e-13)


def test_rotate_broadcasts_one_q_or_one_v(rng, qs):
    v = rng.normal(size=(N, 3))
    out = quat.rotate(qs[0], v)
    np.testing.assert_allclose(out, to_scipy(qs[0]).apply(v), atol=1e-13)
    out = quat.rotate(qs, [0.0, 0.0, 9.81])
    np.testing.assert_allclose(out, to_scipy(qs).apply([0.0, 0.0, 9.81]), atol=1e-12)


# -- vectorised shapes and broadcasting ---------------------------------------------------------------------
def test_functions_accept_leading_dimensions(rng):
    q = random_quaternions(rng, (4, 5))
    v = rng.normal(size=(4, 5, 3))
    flat_q, flat_v = q.reshape(-1, 4), v.reshape(-1, 3)
    cases = [
        (quat.to_matrix(q), quat.to_matrix(flat_q), (4, 5, 3, 3)),
        (quat.log(q), quat.log(flat_q), (4, 5, 3)),
        (quat.exp(v), quat.exp(flat_v), (4, 5, 4)),
        (quat.to_euler_zyx(q), quat.to_euler_zyx(flat_q), (4, 5, 3)),
        (quat.from_euler_zyx(v), quat.from_euler_zyx(flat_v), (4, 5, 4)),
        (quat.rotate(q, v), quat.rotate(flat_q, flat_v), (4, 5, 3)),
        (quat.conjugate(q), quat.conjugate(flat_q), (4, 5, 4)),
        (quat.angle(q), quat.angle(flat_q), (4, 5)),
        (quat.from_matrix(quat.to_matrix(q)), quat.from_matrix(quat.to_matrix(flat_q)), (4, 5, 4)),
    ]
    for nd, flat, shape in cases:
        assert nd.shape == shape
        np.testing.assert_allclose(nd.reshape(flat.shape), flat, atol=0)


def test_multiply_and_rotate_broadcast(rng):
    a = random_quaternions(rng, (6, 1))
    b = random_quaternions(rng, (1, 7))
    ab = quat.multiply(a, b)
    assert ab.shape == (6, 7, 4)
    for i in range(6):
        for j in range(7):
            np.testing.assert_allclose(ab[i, j], quat.multiply(a[i, 0], b[0, j]), atol=0)
    v = rng.normal(size=(7, 3))
    out = quat.rotate(a, v)  # (6, 1, 4) with (7, 3) -> (6, 7, 3)
    assert out.shape == (6, 7, 3)
    np.testing.assert_allclose(out[2], to_scipy(a[2, 0]).apply(v), atol=1e-13)
    single = quat.multiply(a[:, 0], b[0, 0])  # (6, 4) with (4,)
    np.testing.assert_allclose(single, ab[:, 0], atol=0)


# -- interpolate (slerp) ----------------------------------------------------------------------------------
@pytest.fixture
def series(rng):
    t = 100.0 + np.cumsum(rng.uniform(0.006, 0.014, 60))
    q = from_scipy(Rotation.random(60, random_state=7))
    # consecutive samples close together (as a real log), mixed hemispheres
    q = quat.multiply(q[0], quat.exp(np.cumsum(rng.normal(0.0, 0.05, (60, 3)), axis=0)))
    q[::3] *= -1.0
    return t, q


def test_interpolate_endpoints_and_samples_are_exact(series):
    t, q = series
    out, ok = quat.interpolate(t, q, t)
    assert ok.all()
    assert_same_rotation(out, q, atol=1e-14)
    np.testing.assert_allclose(quat.canonical(out[[0, -1]]), quat.canonical(q[[0, -1]]), atol=1e-15)


def test_interpolate_matches_scipy_slerp(series, rng):
    t, q = series
    mid = 0.5 * (t[:-1] + t[1:])
    rand = np.sort(rng.uniform(t[0], t[-1], 300))
    ref = Slerp(t, to_scipy(q))
    for tq in (mid, rand):
        out, ok = quat.interpolate(t, q, tq)
        assert ok.all() and out.shape == (tq.size, 4)
        err = quat.angle(quat.multiply(quat.conjugate(out), from_scipy(ref(tq))))
        assert err.max() < 1e-12
    # the midpoint is half the relative rotation from the left sample
    out, _ = quat.interpolate(t, q, mid)
    half = quat.multiply(q[:-1], quat.exp(0.5 * quat.log(quat.multiply(quat.conjugate(q[:-1]), q[1:]))))
    assert_same_rotation(out, half)


def test_interpolate_ok_flags(series):
    t, q = series
    valid = np.ones(t.size, bool)
    valid[20] = False
    t_gap = t.copy()
    t_gap[40:] += 0.5  # a 0.5 s gap between samples 39 and 40
    queries = np.array([t[0] - 1e-3, t_gap[-1] + 1e-3,            # outside
                        0.5 * (t[19] + t[20]), 0.5 * (t[20] + t[21]), t[20],  # next to the invalid sample
                        0.5 * (t[25] + t[26]),                   # fine
                        0.5 * (t_gap[39] + t_gap[40]),            # inside the gap
                        t_gap[0], t_gap[-1]])                     # the ends themselves
    out, ok = quat.interpolate(t_gap, q, queries, valid, max_gap=0.05)
    np.testing.assert_array_equal(ok, [False, False, False, False, False, True, False, True, True])
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-14)
    # without a max_gap the gap is interpolated
    _, ok = quat.interpolate(t_gap, q, queries[6:7], valid)
    assert ok[0]
    # no valid mask: only the outside queries fail
    _, ok = quat.interpolate(t_gap, q, queries, max_gap=1.0)
    np.testing.assert_array_equal(ok, [False, False, True, True, True, True, True, True, True])
