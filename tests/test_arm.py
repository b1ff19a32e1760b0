import jax.numpy as jnp
import numpy as np

from pvrnn.arm import PID, forward_kinematics, joint_radians, pid_track


def test_joint_angle_mapping():
    assert joint_radians(-0.8) == 0.0
    np.testing.assert_allclose(joint_radians(0.8), np.pi)
    np.testing.assert_allclose(joint_radians(0.0), np.pi / 2)


def test_forward_kinematics_example_and_direct(rng):
    np.testing.assert_allclose(forward_kinematics(np.zeros(3)), [0.3, -0.4], atol=1e-12)
    m = rng.uniform(-0.8, 0.8, size=(50, 3))
    th = (m + 0.8) * np.pi / 1.6
    p1, p2, p3 = th[:, 0], th[:, 0] + th[:, 1], th[:, 0] + th[:, 1] + th[:, 2]
    x = -(0.1 * np.cos(p1) + 0.3 * np.cos(p2) + 0.5 * np.cos(p3))
    y = 0.1 * np.sin(p1) + 0.3 * np.sin(p2) + 0.5 * np.sin(p3)
    np.testing.assert_allclose(forward_kinematics(m), np.stack([x, y], -1), atol=1e-12)
    # the JAX path computes the same
    np.testing.assert_allclose(forward_kinematics(jnp.asarray(m, jnp.float32)), np.stack([x, y], -1), atol=1e-5)


def _pid_reference(y0, g, n=49, kp=0.3, ki=0.3, kd=0.02):
    y, e1, e2 = y0, 0.0, 0.0
    for _ in range(n):
        e = g - y
        y = y + kp * (e - e1) + ki * e + kd * ((e - e1) - (e1 - e2))
        e1, e2 = e, e1
    return y


def test_pid_converges_as_specified(rng):
    y0 = rng.uniform(-0.5, 0.5, size=(20, 3))
    g = rng.uniform(-0.5, 0.5, size=(20, 3))
    y = np.asarray(pid_track(jnp.asarray(y0), jnp.asarray(g)))
    ref = _pid_reference(y0, g)
    np.testing.assert_allclose(y, ref, atol=1e-6)
    # y_49 ≈ g + (y_0 − g)·4e-6
    ratio = (ref - g) / (y0 - g)
    np.testing.assert_allclose(ratio, 4e-6, rtol=0.5)
    assert np.abs(y - g).max() < 1e-5


def test_pid_respects_joint_limits():
    y = np.asarray(pid_track(jnp.zeros(3), jnp.asarray([0.95, -0.99, 0.5])))
    assert np.all(np.abs(y) <= 0.8 + 1e-7)
    np.testing.assert_allclose(y, [0.8, -0.8, 0.5], atol=1e-5)


def test_pid_gains_are_parameters():
    slow = pid_track(jnp.zeros(3), jnp.ones(3) * 0.5, PID(kp=0.01, ki=0.01, kd=0.0, updates=5))
    assert float(slow[0]) < 0.2
