"""Tactile skin and wrench, checked against independent quantities: the analytic peak of the
Gaussian kernel, MuJoCo's own contact forces, the drive's actuator force, and the frames."""

import mujoco
import numpy as np
import pytest

from forcediff.schema import AXIS_X, AXIS_Y, AXIS_Z, LEFT, RIGHT, make_action
from forcediff.sim.calibration import custom_scene, move_to
from forcediff.sim.objects import OBJECT_KINDS
from forcediff.sim.sensors import SkinConfig, kernel_weights, tcp_to_sensor
from forcediff.tactile import tactile_image

WALL_Y = 0.19


@pytest.fixture(scope="module")
def env():
    from forcediff.sim import CabinetEnv

    e = CabinetEnv(sensor_noise=False, camera=False)
    yield e
    e.close()


# ------------------------------------------------------------------------------------
# Kernel and frames (no simulation)
# ------------------------------------------------------------------------------------
def test_taxel_layout_row_major_top_row_first_column_zero_at_tip():
    cfg = SkinConfig()
    xz = cfg.taxel_xz()
    assert xz.shape == (49, 2)
    assert xz[0, 1] > xz[7, 1]  # row 0 is the top edge
    assert xz[0, 0] > xz[1, 0]  # column 0 nearest the tip (largest x_tcp)
    np.testing.assert_allclose(np.diff(xz[:7, 0]), -cfg.pitch)
    np.testing.assert_allclose(xz[24], [cfg.center_x, 0.0], atol=1e-12)  # centre taxel


def test_kernel_conserves_force_for_any_point():
    cfg = SkinConfig()
    rng = np.random.default_rng(0)
    pts = np.stack([cfg.center_x + rng.uniform(-0.03, 0.03, 100), rng.uniform(-0.03, 0.03, 100)], 1)
    w = kernel_weights(pts, cfg)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-12)
    assert (w >= 0).all()


@pytest.mark.parametrize("sigma", [0.01, 0.0086, 0.005])
def test_point_load_peak_matches_analytic_gaussian(sigma):
    """Point load on the centre taxel: peak fraction = 1 / (Σ_i exp(-(i p)² / 2σ²))², the
    separable 1-D sum over the 7 taxel offsets (i = -3..3)."""
    cfg = SkinConfig(sigma=sigma)
    i = np.arange(-3, 4)
    analytic = 1.0 / np.exp(-(i * cfg.pitch) ** 2 / (2 * sigma ** 2)).sum() ** 2
    w = kernel_weights(cfg.taxel_xz()[24:25], cfg)
    assert w.max() == pytest.approx(analytic, rel=1e-12)
    assert w.argmax() == 24
    if sigma == 0.01:
        assert analytic == pytest.approx(0.1181, abs=5e-4)  # the σ = 1 cm skin: 11.8 %
    # corner taxel: one-sided sums (i = 0..6)
    j = np.arange(7)
    corner = 1.0 / np.exp(-(j * cfg.pitch) ** 2 / (2 * sigma ** 2)).sum() ** 2
    assert kernel_weights(cfg.taxel_xz()[0:1], cfg).max() == pytest.approx(corner, rel=1e-12)


def test_sigma_zero_bins_on_nearest_taxel():
    cfg = SkinConfig(sigma=0.0)
    w = kernel_weights(cfg.taxel_xz()[[3, 30]] + 0.001, cfg)
    assert w[0, 3] == 1.0 and w[1, 30] == 1.0 and w.sum() == 2.0


def test_sensor_frames_follow_schema():
    # a press into the left face from outside: force on the EE along -y_tcp -> z negative
    f = np.array([0.0, -2.0, 0.0])
    assert tcp_to_sensor(f, LEFT)[AXIS_Z] == -2.0
    assert tcp_to_sensor(-f, RIGHT)[AXIS_Z] == -2.0
    up = np.array([0.0, 0.0, 1.0])
    assert tcp_to_sensor(up, LEFT)[AXIS_Y] == 1.0   # y up on the left sensor
    assert tcp_to_sensor(up, RIGHT)[AXIS_Y] == -1.0  # y down on the right one
    back = np.array([-1.0, 0.0, 0.0])  # toward the wrist
    assert tcp_to_sensor(back, LEFT)[AXIS_X] == tcp_to_sensor(back, RIGHT)[AXIS_X] == 1.0


# ------------------------------------------------------------------------------------
# In simulation: press objects against a side face
# ------------------------------------------------------------------------------------
def _press(env, kind, yaw=0.0, side=+1, extra=0.005, x_obj=0.2):
    """Push ``kind`` (backed by the side wall) with the end-effector's left (side=+1) or
    right (side=-1) face, the patch centre level with the object; returns the last info."""
    k = OBJECT_KINDS[kind]
    half = k.radius if (k.shape == "can" or yaw == 0) else k.radius * np.sqrt(2)
    y_obj = side * (WALL_Y - half - 0.0005)
    scene = custom_scene([("red_small_can", 0.49, -side * 0.15), (kind, x_obj, y_obj, yaw)])
    env.reset(seed=0, options={"scene": scene})
    tip_x = x_obj - SkinConfig().center_x
    y_face = y_obj - side * half
    y0 = y_face - side * 0.0225
    move_to(env, [-0.05, y0, 0.06], speed=0.2)
    move_to(env, [tip_x, y0, 0.06], speed=0.2)
    return move_to(env, [tip_x, y_face - side * (0.0125 - extra), 0.06], speed=0.02, settle=10)[-1][1]


def _patch_contact_total(env, side):
    """Independent sum of MuJoCo's contact forces on one side patch (TCP frame, force on
    the end-effector), straight from mj_contactForce."""
    m, d = env.model, env.data
    cfg = env.skin_cfg
    R = d.xmat[env.ee_body].reshape(3, 3)
    tcp = d.xpos[env.ee_body]
    skin = {m.geom("ee_plate").id, m.geom("ee_nose").id}
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
        if not ({g1, g2} & skin):
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        f = d.contact.frame[i].reshape(3, 3).T @ f6[:3]
        f = f if g2 in skin else -f
        p = R.T @ (d.contact.pos[i] - tcp)
        tol = cfg.patch_size / 2 + cfg.edge_tolerance
        on = abs(p[0] - cfg.center_x) <= tol and abs(p[2]) <= tol and np.sign(p[1]) == side
        if on and abs(p[1]) >= cfg.min_side_offset:
            total += R.T @ f
    return total


PEAKS = {}


@pytest.mark.parametrize("case", ["flat_box_face", "can_line", "box_corner"])
def test_patch_taxels_sum_to_mujoco_contact_force(env, case):
    kind, yaw = {"flat_box_face": ("yellow", 0.0), "can_line": ("green", 0.0),
                 "box_corner": ("black", np.pi / 4)}[case]
    info = _press(env, kind, yaw)
    from forcediff.sim.sensors import ContactSensors

    # one physics step accumulated alone, compared with the same step's contact forces
    s = ContactSensors(env.model, env.skin_cfg)
    s.accumulate(env.data)
    wrench, tactile = s.period_means()
    ref = tcp_to_sensor(_patch_contact_total(env, +1), LEFT)
    assert np.linalg.norm(ref) > 5.0  # a real press
    np.testing.assert_allclose(tactile[LEFT].sum(axis=0), ref, rtol=1e-9, atol=1e-9)
    assert np.abs(tactile[RIGHT]).max() == 0.0
    # the press balances the drive: contact force along y ≈ −(y actuator force)
    np.testing.assert_allclose(info["privileged"]["wrench_true"][1], -env.data.actuator_force[1],
                               atol=0.6)
    # peak per taxel: spread, never above the single-point (corner taxel) kernel bound
    total = np.linalg.norm(ref)
    peak = np.linalg.norm(tactile, axis=-1).max()
    j = np.arange(7)
    corner = 1.0 / np.exp(-(j * env.skin_cfg.pitch) ** 2 / (2 * env.skin_cfg.sigma ** 2)).sum() ** 2
    assert 0.0 < peak <= corner * total + 1e-9
    PEAKS[case] = (peak, total)
    print(f"{case}: contact {total:.2f} N on the patch -> peak taxel {peak:.2f} N "
          f"({100 * peak / total:.1f} %)")


def test_wrench_sign_pushing_ahead_reads_negative_fx(env):
    scene = custom_scene([("red_small_can", 0.49, -0.15), ("yellow", 0.4925, 0.0)])
    env.reset(seed=0, options={"scene": scene})
    info = move_to(env, [0.47, 0.0, 0.06], speed=0.1, settle=10)[-1][1]
    w = info["privileged"]["wrench_true"]
    assert w[0] < -10.0  # box against the back wall, pushed by the tip
    np.testing.assert_allclose(w[0], -env.data.actuator_force[0], atol=0.6)


@pytest.mark.parametrize("side", [+1, -1])
def test_shear_up_the_end_effector_raises_green(env, side):
    """Press an object, then move the end-effector down: friction on the skin points up
    the end-effector, so G rises above 127 on the pressed block (left or right alike)."""
    _press(env, "yellow", 0.0, side=side)
    sp = env.privileged()["setpoint"]
    for k in range(5):
        info = env.step(make_action([sp[0], sp[1], sp[2] - 0.003 * (k + 1)], 0.0, False))[4]
    img = tactile_image(info["privileged"]["tactile_true"])
    block = img[0:10] if side > 0 else img[10:20]
    pressed = block[..., 0] > 10
    assert pressed.sum() >= 5
    assert block[..., 1][pressed].mean() > 130


# ------------------------------------------------------------------------------------
# The wrench sums, step by step, against a brute-force loop over MuJoCo's contacts
# ------------------------------------------------------------------------------------
def _wrench_oracle(env, held_body: int) -> np.ndarray:
    """One physics step's TCP-frame wrench on the end-effector (and the object it holds),
    contact by contact: every contact of an end-effector geom or the held object's, except
    those between the two, plus the held object's weight."""
    m, d = env.model, env.data
    ee_geoms = {m.geom(n).id for n in ("ee_plate", "ee_nose", "ee_mount")}
    tcp = d.xpos[env.ee_body]
    R = d.xmat[env.ee_body].reshape(3, 3)
    force, torque, f6 = np.zeros(3), np.zeros(3), np.zeros(6)
    for i in range(d.ncon):
        g = (int(d.contact.geom1[i]), int(d.contact.geom2[i]))
        on_ee = [gi in ee_geoms for gi in g]
        on_held = [held_body >= 0 and m.geom_bodyid[gi] == held_body for gi in g]
        ours = [a or b for a, b in zip(on_ee, on_held)]
        if not any(ours) or all(ours):   # untouched, or inside the end-effector + held pair
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        f = d.contact.frame[i].reshape(3, 3).T @ f6[:3]    # on geom2
        f = f if ours[1] else -f
        force += f
        torque += np.cross(d.contact.pos[i] - tcp, f)
    if held_body >= 0:
        w = np.array([0.0, 0.0, -9.81 * m.body_mass[held_body]])
        force += w
        torque += np.cross(d.xipos[held_body] - tcp, w)
    return np.concatenate([R.T @ force, R.T @ torque])


def _check_every_period(env, every: int = 1) -> dict:
    """Patch ContactSensors so that every ``every``-th control period's mean wrench is compared
    with the mean of :func:`_wrench_oracle` over its physics steps; returns the counts of
    steps per branch (and ``restore``). The sensors evaluate a period's contacts together when
    its means are read, so the check is per period, over many steps at once."""
    from forcediff.sim.sensors import ContactSensors

    originals = accumulate, reset, means = (ContactSensors.accumulate, ContactSensors.reset_period,
                                            ContactSensors.period_means)
    checked = {"touch": 0, "free": 0, "held": 0}
    periods = iter(range(10 ** 9))
    oracle: dict[int, np.ndarray | None] = {}

    def checked_reset(sensors):
        reset(sensors)
        oracle[id(sensors)] = None if next(periods) % every else np.zeros(6)

    def checked_accumulate(sensors, data, held_body=-1):
        accumulate(sensors, data, held_body)
        if oracle.get(id(sensors)) is not None:
            step = _wrench_oracle(env, held_body)
            oracle[id(sensors)] += step
            checked["held" if held_body >= 0 else ("touch" if np.any(step) else "free")] += 1

    def checked_means(sensors):
        wrench, tactile = means(sensors)
        if oracle.get(id(sensors)) is not None:
            np.testing.assert_allclose(wrench, oracle[id(sensors)] / max(sensors._n, 1), rtol=1e-9, atol=1e-9)
        return wrench, tactile

    ContactSensors.accumulate, ContactSensors.reset_period = checked_accumulate, checked_reset
    ContactSensors.period_means = checked_means

    def restore():
        ContactSensors.accumulate, ContactSensors.reset_period, ContactSensors.period_means = originals

    return checked, restore


def _sweep_through_clutter(env, steps: int = 90) -> None:
    """Into the clutter of eval scene 0, weaving (the simulator benchmark's sweep)."""
    from forcediff.task import eval_seed

    env.reset(seed=eval_seed(0))
    for i in range(steps):
        x = min(-0.12 + 0.0025 * i, 0.42)
        y = 0.04 * np.sin(2 * np.pi * i / 40.0)
        yaw = 0.15 * np.sin(2 * np.pi * i / 40.0)
        *_, terminated, truncated, _ = env.step(make_action([x, y, 0.06], yaw, False))
        if terminated or truncated:
            break


def test_wrench_sums_match_a_brute_force_contact_loop_while_sweeping_through_clutter():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    checked, restore = _check_every_period(env)
    try:
        _sweep_through_clutter(env)
    finally:
        restore()
        env.close()
    assert checked["touch"] > 50 and checked["free"] > 50, checked


@pytest.mark.slow
def test_wrench_sums_match_a_brute_force_contact_loop_while_pushing_and_holding():
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.task import eval_seed

    env = CabinetEnv(sensor_noise=False, camera=False)
    checked, restore = _check_every_period(env, every=20)   # the oracle is slow
    try:
        expert = ScriptedExpert(env)
        res = run_episode(env, expert, seed=eval_seed(1), record=False, max_steps=700)
    finally:
        restore()
        env.close()
    assert res.success
    assert min(checked.values()) > 20, checked        # every branch seen many times


def _with_step_by_step_twin() -> tuple[dict, callable]:
    """Patch ContactSensors so that every sensor has a twin that evaluates its contacts after
    every physics step (``batch_periods=False``: each step alone, as contact-by-contact code
    does) while the sensor itself evaluates a control period's contacts in one pass when its
    means are read; every period's means and last contacts must be bitwise the twin's.
    Returns counts and ``restore``."""
    from forcediff.sim.sensors import ContactSensors

    accumulate, means = ContactSensors.accumulate, ContactSensors.period_means
    twins: dict[int, ContactSensors] = {}
    seen = {"periods": 0, "touching": 0, "holding": 0, "many": 0}

    def twin_of(sensors):
        if id(sensors) not in twins:
            twins[id(sensors)] = ContactSensors(sensors.model, sensors.skin)
            twins[id(sensors)].batch_periods = False
        return twins[id(sensors)]

    def both_accumulate(sensors, data, held_body=-1):
        accumulate(sensors, data, held_body)
        if sensors._last_row is not None:   # this step's contacts: 8 or more are summed pairwise
            seen["many"] += len(sensors._blocks[-1][1]) >= 8
        twin = twin_of(sensors)
        if sensors._n == 1:
            twin.reset_period()
        accumulate(twin, data, held_body)
        assert not twin._tcp   # evaluated at once
        seen["holding"] += held_body >= 0

    def both_means(sensors):
        wrench, tactile = means(sensors)
        t_wrench, t_tactile = means(twin_of(sensors))
        assert wrench.tobytes() == t_wrench.tobytes() and tactile.tobytes() == t_tactile.tobytes()
        assert sensors.last_ee_contacts == twin_of(sensors).last_ee_contacts
        seen["periods"] += 1
        seen["touching"] += bool(sensors.last_ee_contacts)
        return wrench, tactile

    ContactSensors.accumulate, ContactSensors.period_means = both_accumulate, both_means

    def restore():
        ContactSensors.accumulate, ContactSensors.period_means = accumulate, means

    return seen, restore


def test_a_periods_contacts_evaluated_together_equal_step_by_step_bitwise_in_clutter():
    from forcediff.sim import CabinetEnv

    env = CabinetEnv(sensor_noise=False, camera=False)
    seen, restore = _with_step_by_step_twin()
    try:
        _sweep_through_clutter(env)
    finally:
        restore()
        env.close()
    assert seen["touching"] > 20, seen


@pytest.mark.slow
def test_a_periods_contacts_evaluated_together_equal_step_by_step_bitwise_holding():
    from forcediff.rollout import run_episode
    from forcediff.sim import CabinetEnv
    from forcediff.sim.expert import ScriptedExpert
    from forcediff.task import eval_seed

    env = CabinetEnv(sensor_noise=False, camera=False)
    seen, restore = _with_step_by_step_twin()
    try:
        res = run_episode(env, ScriptedExpert(env), seed=eval_seed(0), record=False, max_steps=300)
    finally:
        restore()
        env.close()
    assert res.n_steps > 100 and seen["touching"] > 30 and seen["holding"] > 100 and seen["many"] > 100, seen


@pytest.mark.parametrize("seed", range(3))
def test_sums_by_step_are_bitwise_each_steps_own_sums(seed):
    """Force and torque sums of many steps' contacts at once equal, bit for bit, each step's
    own ``zeros + sum(axis=0)`` of its forces and of its torques computed for it alone, for
    1 to 12 contacts a step (numpy sums 8 or more rows of the torques' column-major
    array pairwise)."""
    from forcediff.sim.sensors import ContactSensors, _cross

    rng = np.random.default_rng(seed)
    counts = rng.integers(1, 13, size=40)
    step = np.repeat(np.arange(40), counts)
    arm, f = rng.normal(size=(len(step), 3)) * 0.1, rng.normal(size=(len(step), 3)) * 5
    force, torque = np.zeros((40, 3)), np.zeros((40, 3))
    ContactSensors._add_by_step(force, torque, step, f, _cross(arm, f))
    for s in range(40):
        rows = step == s
        own_f, own_t = np.zeros(3), np.zeros(3)
        own_f += f[rows].sum(axis=0)
        own_t += _cross(arm[rows], f[rows]).sum(axis=0)
        assert force[s].tobytes() == own_f.tobytes() and torque[s].tobytes() == own_t.tobytes(), s
    assert (counts >= 8).any() and (counts < 8).any()
