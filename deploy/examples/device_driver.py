"""A minimal device driver for a waveteleop daemon's plant interface (README "Devices and axes").

It stands in for a real robot or haptic device: a 3-axis point mass of 1 kg. Replace the two marked lines with
your hardware's API (read the joint/Cartesian state; apply a force). Run it beside a daemon started with
``--device zenoh --dof 3``:

    python deploy/examples/device_driver.py --role slave

The daemon listens for it on tcp/127.0.0.1:7461 (slave) or 7460 (master); the messages are the CDR-encoded
ROS 2 types waveteleop/msg/DeviceState and DeviceCommand (common/wire/devicemsg.py), so a C++ or ROS 2 node can
speak them as well.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.io.zdevice import DeviceLinkConfig, DeviceServer


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", default="slave", choices=("master", "slave"))
    ap.add_argument("--session", default="default")
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    dof, dt, mass = 3, 1e-3, 1.0
    x, xdot = np.zeros(dof), np.zeros(dof)
    force, damping, safe = np.zeros(dof), np.zeros(dof), True
    with DeviceServer(DeviceLinkConfig(session=args.session, role=args.role, dof=dof)) as dev:
        t_end = time.monotonic() + args.seconds
        while time.monotonic() < t_end:
            cmd = dev.poll_command()  # the newest command, or None
            if cmd is not None:
                force, damping, safe = cmd.force, cmd.damping, bool(cmd.safe)
            f = np.zeros(dof) - 20.0 * xdot if safe else force - damping * xdot  # safe: brake
            # -- hardware: apply f, then read the state back. Here: the mass, semi-implicit Euler.
            xdot = xdot + dt * f / mass
            x = x + dt * xdot
            dev.publish_state(time.monotonic_ns(), x, xdot, np.full(dof, np.nan))  # f_ext not measured
            time.sleep(dt)


if __name__ == "__main__":
    main()
