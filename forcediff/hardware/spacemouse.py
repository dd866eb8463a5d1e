"""3Dconnexion SpaceMouse input through pyspacemouse.

Real devices need the HID API library at run time (Debian/Ubuntu: ``apt install
libhidapi-hidraw0``; and read access to ``/dev/hidraw*``, e.g. a udev rule). The axis
convention is passed explicitly: ``AxisConvention.HID_Z_UP`` (right-handed, Z up; X to the
operator's right, Y away from the operator, yaw positive counter-clockwise seen from above).

The operator stands in front of the cabinet looking in, so the device maps to the cabinet
frame as x_cab = Y (push away = into the cabinet), y_cab = -X (push left = +y), z_cab = Z,
yaw = yaw. Roll and pitch are ignored (the end-effector stays level). The left button
switches suction on, the right one releases; both together end the episode ('done').
"""

from __future__ import annotations

import numpy as np

from forcediff.hardware.teleop import TeleopCommand

AXIS_MAP = np.array([[0, 1, 0, 0],
                     [-1, 0, 0, 0],
                     [0, 0, 1, 0],
                     [0, 0, 0, 1]], dtype=np.float64)
"""(vx_cab, vy_cab, vz_cab, vyaw) = AXIS_MAP @ (X, Y, Z, yaw) in HID_Z_UP axes."""


def open_spacemouse(device: str | None = None, hid_device=None):
    """A pyspacemouse ``SpaceMouseDevice`` in the HID_Z_UP convention.

    Args:
        device: device name from pyspacemouse's table (e.g. 'SpaceMouseWireless'); None = first
            connected.
        hid_device: an already-opened-or-openable easyhid-like device (tests pass a fake);
            requires ``device``.
    """
    import pyspacemouse
    from pyspacemouse import AxisConvention

    if hid_device is None:
        try:
            return pyspacemouse.open(device=device, axis_convention=AxisConvention.HID_Z_UP)
        except (RuntimeError, AttributeError, OSError) as e:
            raise RuntimeError(f"cannot open a SpaceMouse ({device or 'auto-detect'}): {e}. Real devices "
                               "need the HID API (Debian: apt install libhidapi-hidraw0) and access "
                               "to /dev/hidraw*") from e
    if device is None:
        raise ValueError("open_spacemouse(hid_device=...) needs the device name for its spec")
    spec = pyspacemouse.get_device_specs()[device]
    spec = pyspacemouse.apply_axis_convention(spec, AxisConvention.HID_Z_UP)
    mouse = pyspacemouse.SpaceMouseDevice(info=spec, device=hid_device)
    mouse.open()
    hid_device.set_nonblocking(True)
    return mouse


class SpaceMouseInput:
    """``poll()`` drains the device's pending reports and returns a :class:`TeleopCommand`.

    Args:
        mouse: a pyspacemouse ``SpaceMouseDevice`` (see :func:`open_spacemouse`).
        max_reads: reports read per poll at most (the device sends ~60-120 per second).
    """

    def __init__(self, mouse, max_reads: int = 64):
        self.mouse = mouse
        self.max_reads = max_reads
        self._buttons = [0, 0]

    def poll(self) -> TeleopCommand:
        state = self.mouse.read()
        for _ in range(self.max_reads - 1):
            t = state.t
            state = self.mouse.read()
            if state.t == t:  # nothing new
                break
        raw = np.array([state.x, state.y, state.z, state.yaw], dtype=np.float64)
        v = AXIS_MAP @ raw
        b = list(state.buttons)[:2] + [0] * max(0, 2 - len(state.buttons))
        pressed = [b[i] and not self._buttons[i] for i in range(2)]
        self._buttons = b
        suction, end = None, None
        if b[0] and b[1]:
            end = "done"
        elif pressed[0]:
            suction = True
        elif pressed[1]:
            suction = False
        return TeleopCommand(v, suction, end)

    def close(self) -> None:
        self.mouse.close()
