"""SpaceMouse (pyspacemouse's own device class fed canned HID reports), keyboard teleop,
the teleop agent's increments and limits."""

from __future__ import annotations

import os

import numpy as np
import pytest

from forcediff.hardware.spacemouse import SpaceMouseInput, open_spacemouse
from forcediff.hardware.teleop import TeleopAgent, TeleopCommand, TeleopLimits
from forcediff.schema import CONTROL_DT, quat_to_yaw, yaw_to_quat


class FakeHID:
    """Stands in for an easyhid.Device: returns queued HID reports, then nothing."""

    product_string = "SpaceMouse Wireless"
    manufacturer_string = "3Dconnexion"
    release_number = 0x0440
    serial_number = "AB"

    def __init__(self, reports):
        self.reports = list(reports)
        self.opened = self.closed = False
        self.nonblocking = None

    def open(self):
        self.opened = True

    def close(self):
        self.closed = True

    def set_nonblocking(self, v):
        self.nonblocking = v

    def read(self, size):
        return bytes(self.reports.pop(0)) if self.reports else b""


def axis_report(x=0, y=0, z=0, rx=0, ry=0, rz=0):
    """HID report id 1: six little-endian int16 raw axes (x, y, z, Rx, Ry, Rz)."""
    return b"\x01" + np.array([x, y, z, rx, ry, rz], "<i2").tobytes()


def button_report(left=False, right=False):
    return bytes([3, (1 if left else 0) | (2 if right else 0)])


def test_spacemouse_maps_hid_axes_to_cabinet_rates_and_buttons_to_suction():
    # 350 raw counts = full deflection. HID_Z_UP: X = +HID_x, Y = -HID_y, Z = -HID_z, yaw = -HID_Rz
    hid = FakeHID([axis_report(x=175, y=-350, z=-70, rx=300, ry=300, rz=-35), button_report(left=True)])
    mouse = open_spacemouse("SpaceMouseWireless", hid_device=hid)
    assert hid.opened and hid.nonblocking is True
    inp = SpaceMouseInput(mouse)
    cmd = inp.poll()
    # device X = 0.5 (right), Y = 1.0 (away), Z = 0.2 (up), yaw = 0.1
    # cabinet: x = Y = 1.0, y = -X = -0.5, z = Z = 0.2, yaw = 0.1; roll/pitch ignored
    np.testing.assert_allclose(cmd.velocity, [1.0, -0.5, 0.2, 0.1], atol=1e-9)
    assert cmd.suction is True and cmd.end is None
    hid.reports += [button_report(), button_report(right=True)]
    assert inp.poll().suction is False  # release on the right button
    hid.reports += [button_report(left=True, right=True)]
    assert inp.poll().end == "done"
    inp.close()
    assert hid.closed


class Scripted:
    def __init__(self, cmds):
        self.cmds = list(cmds)

    def poll(self):
        return self.cmds.pop(0) if self.cmds else TeleopCommand(np.zeros(4))


def _obs(pos, yaw=0.0):
    return {"tcp_pose": np.array([[*pos, *yaw_to_quat(yaw)]], np.float32)}


def test_teleop_agent_integrates_increments_with_speed_limits_and_deadzone():
    lim = TeleopLimits(max_speed=0.1, max_yaw_rate=0.5, deadzone=0.1, max_lead=1.0)
    agent = TeleopAgent(Scripted([TeleopCommand(np.array([1.0, -0.5, 0.05, 2.0]), suction=True),
                                  TeleopCommand(np.array([1.0, 0, 0, 0]))]), lim)
    agent.reset(0)
    a1 = agent.act(_obs([0.0, 0.0, 0.06]), {})
    assert a1.shape == (1, 8)
    # x: full speed 0.1 m/s for 0.1 s; y: half; z under the deadzone; yaw clipped to 1 -> 0.05 rad
    np.testing.assert_allclose(a1[0, :3], [0.1 * CONTROL_DT, -0.05 * CONTROL_DT, 0.06], atol=1e-7)
    assert quat_to_yaw(a1[0, 3:7]) == pytest.approx(0.5 * CONTROL_DT, abs=1e-6)
    assert a1[0, 3] == 0 and a1[0, 4] == 0  # roll and pitch stay level
    assert a1[0, 7] == 1.0
    a2 = agent.act(_obs([0.0, 0.0, 0.06]), {})  # increments accumulate on the command
    assert a2[0, 0] == pytest.approx(0.2 * CONTROL_DT) and a2[0, 7] == 1.0


def test_teleop_command_does_not_run_away_from_a_blocked_arm():
    agent = TeleopAgent(Scripted([TeleopCommand(np.array([1.0, 0, 0, 0]))] * 50),
                        TeleopLimits(max_speed=0.1, max_lead=0.02))
    agent.reset(0)
    for _ in range(50):
        a = agent.act(_obs([0.1, 0.0, 0.06]), {})  # the arm does not move
    assert a[0, 0] == pytest.approx(0.12, abs=1e-6)


def test_keyboard_input_from_pygame_events():
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import pygame

    from forcediff.hardware.keyboard import KeyboardInput

    pygame.display.init()
    try:
        pygame.display.set_mode((8, 8))
        kb = KeyboardInput()
        for k in (pygame.K_w, pygame.K_a, pygame.K_q, pygame.K_g):
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=k))
        cmd = kb.poll()
        np.testing.assert_array_equal(cmd.velocity, [1, 1, 0, 1])
        assert cmd.suction is True
        pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_a))
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_h))
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE))
        cmd = kb.poll()
        np.testing.assert_array_equal(cmd.velocity, [1, 0, 0, 1])
        assert cmd.suction is False and cmd.end == "discard"
    finally:
        pygame.display.quit()
