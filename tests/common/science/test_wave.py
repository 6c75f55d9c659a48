"""Wave transform, eq. (1): round trips and the energy identity at both ports."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from common.science.wave import decode, encode, master_transform, port_power, slave_transform

fin = st.floats(-1e3, 1e3, allow_nan=False)
imp = st.floats(0.01, 1e3)


@given(fin, fin, imp)
def test_encode_decode_round_trip(xdot, F, b):
    u, v = encode(xdot, F, b)
    x2, F2 = decode(u, v, b)
    assert np.isclose(x2, xdot, rtol=1e-9, atol=1e-9)
    assert np.isclose(F2, F, rtol=1e-9, atol=1e-7)


def assert_port_is_eq1(xdot, F, b, u_port, v_port):
    """The port's waves are eq. (1) of its velocity and force, and the power identity holds:
    F * xdot = (u^2 - v^2)/2."""
    u, v = encode(xdot, F, b)
    assert np.isclose(u, u_port, rtol=1e-9, atol=1e-6) and np.isclose(v, v_port, rtol=1e-9, atol=1e-6)
    assert np.isclose(F * xdot, port_power(u_port, v_port), rtol=1e-9, atol=1e-5)


@given(fin, fin, imp)
def test_master_port_is_eq1_and_power_identity(xdot_m, v_m, b):
    F_m, u_m = master_transform(xdot_m, v_m, b)
    assert_port_is_eq1(xdot_m, F_m, b, u_m, v_m)  # the power the master puts into the channel


@given(fin, fin, imp)
def test_slave_port_is_eq1_and_power_identity(u_s, F_s, b):
    xdot_sd, v_s = slave_transform(u_s, F_s, b)
    assert_port_is_eq1(xdot_sd, F_s, b, u_s, v_s)  # the power the channel delivers to the slave


def test_transforms_vectorise():
    b = np.array([1.0, 10.0, 100.0])
    F, u = master_transform(np.array([0.1, 0.2, 0.3]), np.array([1.0, -1.0, 0.5]), b)
    for i in range(3):
        Fi, ui = master_transform([0.1, 0.2, 0.3][i], [1.0, -1.0, 0.5][i], b[i])
        assert F[i] == Fi and u[i] == ui
