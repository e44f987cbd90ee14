import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coarm import geometry as g

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)


@st.composite
def unit_quaternions(draw, n=None):
    shape = (4,) if n is None else (n, 4)
    q = draw(arrays(float, shape, elements=finite))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norm < 1e-3, np.array([1.0, 0, 0, 0]), q)
    return g.normalize_quaternions(q)


@st.composite
def poses(draw, n=None):
    shape = (3,) if n is None else (n, 3)
    p = draw(arrays(float, shape, elements=st.floats(-0.5, 0.5, allow_nan=False)))
    return np.concatenate([p, draw(unit_quaternions(n))], axis=-1)


def _naive_angle(q1, q2):
    # the rotation q1^-1 q2 as an angle, via the matrix trace: independent of the dot-product form
    r = g.matrix_from_quaternion(q1).T @ g.matrix_from_quaternion(q2)
    return np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))


@given(poses(), poses())
def test_distance_symmetric_and_sign_invariant(a, b):
    d = g.pose_distance(a, b)
    assert d >= 0
    assert np.isclose(d, g.pose_distance(b, a), atol=1e-12)
    a_flip = a.copy()
    a_flip[3:] *= -1
    b_flip = b.copy()
    b_flip[3:] *= -1
    for x, y in [(a_flip, b), (a, b_flip), (a_flip, b_flip)]:
        assert np.isclose(g.pose_distance(x, y), d, atol=1e-12)


@given(poses())
def test_distance_zero_on_identical_poses(a):
    assert g.pose_distance(a, a) < 1e-7
    flipped = a.copy()
    flipped[3:] *= -1
    assert g.pose_distance(a, flipped) < 1e-7


@given(unit_quaternions(), unit_quaternions())
def test_angle_matches_rotation_matrices(q1, q2):
    assert np.isclose(g.quaternion_angle(q1, q2), _naive_angle(q1, q2), atol=1e-6)


def test_distance_weights_and_arms():
    a = np.array([0, 0, 0, 1, 0, 0, 0.0])
    b = np.array([0.03, 0.04, 0, np.cos(0.25), np.sin(0.25), 0, 0])  # 5 cm, 0.5 rad
    assert np.isclose(g.pose_distance(a, b, 1.0, 0.0), 0.05)
    assert np.isclose(g.pose_distance(a, b, 0.0, 1.0), 0.5)
    assert np.isclose(g.pose_distance(a, b, 2.0, 0.1), 0.1 + 0.05)
    two_a, two_b = np.concatenate([a, a]), np.concatenate([b, a])
    assert np.isclose(g.pose_distance(two_a, two_b), g.pose_distance(a, b))
    with pytest.raises(ValueError):
        g.pose_distance(np.zeros(6), np.zeros(6))


@given(poses(n=6), st.lists(st.booleans(), min_size=6, max_size=6))
@settings(max_examples=60)
def test_mean_invariant_to_sign_flips(samples, flips):
    # keep the orientations within a hemisphere's reach so the mean is well defined
    samples[:, 3:] = g.slerp(np.array([1.0, 0, 0, 0]), samples[:, 3:], 0.3)
    flipped = samples.copy()
    flipped[np.array(flips), 3:] *= -1
    m1 = g.pose_mean(samples)
    m2 = g.pose_mean(flipped)
    assert np.allclose(m1[:3], m2[:3])
    assert np.isclose(g.quaternion_angle(m1[3:], m2[3:]), 0, atol=1e-6)
    assert np.isclose(np.linalg.norm(m1[3:]), 1)


def test_mean_of_two_rotations_is_halfway():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = np.array([np.cos(0.4), 0, 0, np.sin(0.4)])
    m = g.pose_mean(np.array([[0, 0, 0, *q0], [1, 2, 3, *(-q1)]]))
    assert np.allclose(m[:3], [0.5, 1, 1.5])
    assert np.isclose(g.quaternion_angle(m[3:], [np.cos(0.2), 0, 0, np.sin(0.2)]), 0, atol=1e-9)


@given(arrays(float, 3, elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_log_exp_round_trip(r):
    # log is the inverse of exp on the ball |r| < pi
    if np.linalg.norm(r) >= np.pi - 1e-6:
        r = r / np.linalg.norm(r) * (np.pi - 0.1)
    q = g.quaternion_exp(r)
    assert np.isclose(np.linalg.norm(q), 1)
    assert np.allclose(g.quaternion_log(q), r, atol=1e-9)


@given(unit_quaternions())
def test_exp_log_round_trip(q):
    back = g.quaternion_exp(g.quaternion_log(q))
    assert g.quaternion_angle(back, q) < 1e-6
    if np.linalg.norm(q[1:]) > 1e-9:  # log(-1) has no axis and is defined as zero
        assert np.allclose(back, q, atol=1e-9)


def test_log_of_identity_is_zero():
    assert np.allclose(g.quaternion_log([1.0, 0, 0, 0]), 0)
    assert np.allclose(g.quaternion_exp([0.0, 0, 0]), [1, 0, 0, 0])
    tiny = g.quaternion_exp([1e-9, 0, 0])
    assert np.allclose(g.quaternion_log(tiny), [1e-9, 0, 0], atol=1e-15)


@given(unit_quaternions(), unit_quaternions(), st.floats(0, 1))
def test_slerp_endpoints_and_path(q0, q1, f):
    assert np.allclose(g.slerp(q0, q1, 0.0), q0, atol=1e-9)
    end = g.slerp(q0, q1, 1.0)
    assert g.quaternion_angle(end, q1) < 1e-6
    mid = g.slerp(q0, q1, f)
    total = g.quaternion_angle(q0, q1)
    assert np.isclose(g.quaternion_angle(q0, mid), f * total, atol=1e-6)
    assert np.isclose(g.quaternion_angle(mid, q1), (1 - f) * total, atol=1e-6)


@given(unit_quaternions(), unit_quaternions())
def test_product_is_rotation_composition(q1, q2):
    r = g.matrix_from_quaternion(g.quaternion_product(q1, q2))
    assert np.allclose(r, g.matrix_from_quaternion(q1) @ g.matrix_from_quaternion(q2), atol=1e-9)
    ident = g.quaternion_product(q1, g.quaternion_conjugate(q1))
    assert np.allclose(ident, [1, 0, 0, 0], atol=1e-12)


@given(unit_quaternions())
def test_matrix_round_trip_and_ros_order(q):
    back = g.quaternion_from_matrix(g.matrix_from_quaternion(q))
    assert g.quaternion_angle(back, q) < 1e-6
    assert back[0] >= 0
    assert np.array_equal(g.quaternion_from_ros(g.quaternion_to_ros(q)), q)
    assert np.array_equal(g.quaternion_to_ros(q), [q[1], q[2], q[3], q[0]])


def test_matrix_not_quite_orthonormal():
    q = g.normalize_quaternions(np.array([0.3, -0.5, 0.2, 0.7]))
    r = g.matrix_from_quaternion(q) + 1e-3 * np.array([[0.5, -0.2, 0.1], [0.3, 0.1, -0.4], [0, 0.2, 0.1]])
    assert g.quaternion_angle(g.quaternion_from_matrix(r), q) < 2e-3


@given(unit_quaternions(n=12), st.lists(st.booleans(), min_size=12, max_size=12))
def test_sign_continuity(q, flips):
    flipped = q.copy()
    flipped[np.array(flips)] *= -1
    c = g.make_sign_continuous(flipped)
    assert np.all(np.sum(c[1:] * c[:-1], axis=1) >= 0)
    assert np.array_equal(c[0], flipped[0])
    assert np.allclose(np.abs(np.sum(c * q, axis=1)), 1)
