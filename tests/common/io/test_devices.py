"""common.io.devices: the one builder of a daemon's device from ``[device]``."""

from __future__ import annotations

import pytest

from common.errors import UserError
from common.io.devices import DeviceConfig, open_device
from common.science.arm import PlanarArm
from master.core import MasterParams
from slave.core import SlaveParams


def test_sim_is_the_cores_own_and_bad_configs_are_refused():
    assert open_device(DeviceConfig(), "slave", "s", SlaveParams()) is None
    with pytest.raises(ValueError, match="device.kind"):
        DeviceConfig(kind="robot")
    with pytest.raises(ValueError, match="replay_log"):
        DeviceConfig(kind="replay")


def test_a_kind_the_role_cannot_use_is_one_line():
    with pytest.raises(UserError, match="master's device, not the slave's"):
        open_device(DeviceConfig(kind="replay", replay_log="x.mcap"), "slave", "s", SlaveParams())
    with pytest.raises(UserError, match="slave's device, not the master's"):
        open_device(DeviceConfig(kind="arm"), "master", "s", MasterParams())
    with pytest.raises(UserError):  # a missing log: ReplayMaster's own one-line error
        open_device(DeviceConfig(kind="replay", replay_log="/nonexistent.mcap"), "master", "s", MasterParams())


@pytest.mark.parametrize("dof", [2, 3])
def test_the_arm_takes_the_control_dof_and_wall(dof):
    dev = open_device(DeviceConfig(kind="arm"), "slave", "s", SlaveParams(dof=dof))
    assert isinstance(dev, PlanarArm) and dev.dof == dof
    st = dev.read(0)
    assert len(st.x) == dof and not any(st.x)
    with pytest.raises(UserError):  # a planar arm has 2 or 3 joints
        open_device(DeviceConfig(kind="arm"), "slave", "s", SlaveParams(dof=6))


def test_a_zenoh_device_opens_its_own_session_and_closes():
    dev = open_device(DeviceConfig(kind="zenoh", listen=("tcp/127.0.0.1:7493",)), "slave", "devtest",
                      SlaveParams(dof=3))
    try:
        assert dev.dof == 3 and dev.read(0) is None  # no device process: no sample
    finally:
        dev.close()
