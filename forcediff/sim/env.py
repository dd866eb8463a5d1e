"""``CabinetEnv``: the lateral-access cabinet retrieval task as a gymnasium environment.

Registered as ``forcediff/CabinetRetrieval-v0`` on import of :mod:`forcediff.sim`.

Step semantics (10 Hz control, 5 ms physics, 20 physics steps per control step)
-------------------------------------------------------------------------------
``step(action)`` takes the schema's 8-d action ``[x, y, z, qx, qy, qz, qw, g]``: an absolute
TCP pose target in the cabinet frame and a suction command (g > 0.5 = on). The quaternion is
projected to its yaw (roll and pitch are held level). The target is clipped to the safe
workspace :data:`WORKSPACE_LOW` .. :data:`WORKSPACE_HIGH` (x, y, z, yaw); the drive set-point
then moves toward it at most :data:`MAX_LIN_SPEED` / :data:`MAX_YAW_SPEED` (the arm's
trajectory generator), and the compliant, force-limited drive tracks the set-point.

Observation (schema ``OBS_FIELDS``): ``camera`` eye-in-hand RGB at the end of the period;
``tactile`` and ``wrench`` the mean over the period's physics steps plus Gaussian noise
(σ 0.15 N per taxel axis, 1 N per force axis, 0.02 N·m per torque axis; off with
``sensor_noise=False``); ``tcp_pose`` (xyz + quat xyzw, canonical hemisphere) and
``pressure`` (kPa) at the end of the period.

``info`` per step: ``outcome`` (an :class:`~forcediff.safety.Outcome` value; ``fault`` when
a measured wrench, tactile or pressure value is NaN/inf or impossible, which ends the episode
like excessive force does), ``impulse``
(the env's one :class:`~forcediff.safety.ImpulseMonitor`, fed the measured noisy signals),
``success_time`` (s at release, or None), ``sim_time`` (s), ``privileged`` (object names,
kinds, cells, xyz, yaw, tilt, target pose, held state, true wrench and tactile, contacts on
the end-effector), ``clipped`` (whether the action target was clipped).

Planner interface (lookahead; the chosen motion must still be executed by ``step``)
-------------------------------------------------------------------------------------
Mixed into the env from :mod:`forcediff.sim.lookahead`. ``get_state()`` ->
:class:`~forcediff.sim.lookahead.SimState` (a full copy: MuJoCo integration state + warm start,
drive set-point, suction state); ``set_state(state)`` restores it. ``simulate_ahead(actions)``
steps the physics for one control period per action without rendering, noise, the monitor,
the episode clock or the success bookkeeping, returning the noise-free sensor values; use it
inside ``with env.lookahead():`` (restores the state on exit) or pair it with get/set_state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from forcediff.safety import EpisodeJudge, Outcome
from forcediff.schema import (
    ACTION_DIM,
    ACTION_GRIPPER,
    ACTION_POS,
    ACTION_QUAT,
    CAMERA_SIZE,
    CONTROL_DT,
    EPISODE_TIMEOUT_S,
    MAX_EPISODE_STEPS,
    N_TAXELS,
    OBS_FIELDS,
    canonicalize_quat,
    quat_to_yaw,
    quat_wxyz_to_xyzw,
    suction_command,
    yaw_to_quat,
)
from forcediff.sim.lookahead import LookaheadMixin
from forcediff.sim.mjcf import PhysicsConfig, build_mjcf
from forcediff.sim.release import ReleaseWatch
from forcediff.sim.renderers import EnvRenderers
from forcediff.sim.scene import CABINET_DEPTH, CABINET_WIDTH, Scene, sample_scene
from forcediff.sim.sensors import ContactSensors, SkinConfig
from forcediff.sim.suction import Suction, SuctionConfig
from forcediff.task import HOME_POSE, at_home

WORKSPACE_LOW: np.ndarray = np.array([-0.20, -CABINET_WIDTH / 2, 0.035, -math.pi / 3])
"""Lower clip of the action target (x, y, z m; yaw rad). z keeps the plate 5 mm off the floor."""
WORKSPACE_HIGH: np.ndarray = np.array([CABINET_DEPTH - 0.005, CABINET_WIDTH / 2, 0.24, math.pi / 3])
"""Upper clip (x, y, z, yaw); z keeps the wrist mount below the 32 cm ceiling."""
MAX_LIN_SPEED: float = 0.25
"""Set-point speed limit, m/s."""
MAX_YAW_SPEED: float = 1.5
"""Set-point yaw-rate limit, rad/s."""


def config_block(cls, value, name: str):
    """One of the env's settings blocks: ``None`` -> the defaults, an instance as given, a
    mapping (e.g. ``physics: {kp_lin: 1500}`` from a Hydra config or a stored checkpoint env)
    -> the defaults with those fields replaced.

    Raises:
        ValueError: a field the block does not have, naming the block and the valid fields.
    """
    import dataclasses
    from collections.abc import Mapping

    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"CabinetEnv {name}: expected a mapping of {cls.__name__} fields, got {value!r}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - fields)
    if unknown:
        raise ValueError(f"CabinetEnv {name}: unknown field(s) {unknown}; "
                         f"{cls.__name__} has {sorted(fields)}")
    return dataclasses.replace(cls(), **{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})


@dataclass
class NoiseConfig:
    """Gaussian measurement noise, per axis per observation (docs/sim.md)."""

    tactile: float = 0.15
    """N per taxel axis."""
    wrench_force: float = 1.0
    """N per force axis."""
    wrench_torque: float = 0.02
    """N·m per torque axis."""
    pressure: float = 0.1
    """kPa."""


def parse_action(action) -> tuple[np.ndarray, bool, bool]:
    """``(target, suction on, clipped)`` of an 8-d schema action: the drive target (x, y, z,
    yaw) (4,) m / rad clipped to WORKSPACE_LOW .. WORKSPACE_HIGH, the suction command, and
    whether the clipping moved the target. Raises ValueError on a wrong shape, NaN/inf or a
    zero quaternion."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN/inf: {a}")
    q = a[ACTION_QUAT]
    if np.linalg.norm(q) < 1e-6:
        raise ValueError(f"action quaternion (x, y, z, w) has zero norm: {q}")
    raw = np.array([*a[ACTION_POS], quat_to_yaw(q / np.linalg.norm(q))])
    target = np.clip(raw, WORKSPACE_LOW, WORKSPACE_HIGH)
    clipped = bool(np.any(np.abs(target - raw) > 1e-9))
    return target, suction_command(a[ACTION_GRIPPER]), clipped


def _obs_space() -> gym.spaces.Dict:
    spaces = {}
    for k, f in OBS_FIELDS.items():
        if f.dtype == np.uint8:
            spaces[k] = gym.spaces.Box(0, 255, f.shape, np.uint8)
        else:
            spaces[k] = gym.spaces.Box(-np.inf, np.inf, f.shape, np.float32)
    return gym.spaces.Dict(spaces)


def _action_space() -> gym.spaces.Box:
    low = np.array([*WORKSPACE_LOW[:3], -1, -1, -1, -1, 0], dtype=np.float32)
    high = np.array([*WORKSPACE_HIGH[:3], 1, 1, 1, 1, 1], dtype=np.float32)
    return gym.spaces.Box(low, high, (ACTION_DIM,), np.float32)


class CabinetEnv(LookaheadMixin, gym.Env):
    """The cabinet retrieval task (see the module docstring for the full semantics).

    Args:
        sensor_noise: add the measurement noise of :class:`NoiseConfig`.
        render_size: (width, height) of :meth:`render`'s external view, px.
        camera: render the eye-in-hand camera (False: zeros, for physics-only speed).
        render_mode: "rgb_array" (the only mode) or None.
        render_camera: "overhead" or "front" for :meth:`render`.
        fisheye: apply a fisheye-like barrel warp to the eye-in-hand image.
        physics, skin, suction, noise: configuration dataclasses.
        max_episode_steps: truncation (default 120 s at 10 Hz).
        settle_time: physics time (s) run at reset so objects settle before the first obs.
        n_obstacles: (low, high) obstacle-count range of the scene generator; None = the
            paper's 25–28. Sparser scenes are for quick pipeline runs (``scale=smoke``) only.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, sensor_noise: bool = True, render_size: tuple[int, int] = (480, 480),
                 camera: bool = True, render_mode: str | None = "rgb_array",
                 render_camera: str = "overhead", fisheye: bool = False,
                 physics: PhysicsConfig | None = None, skin: SkinConfig | None = None,
                 suction: SuctionConfig | None = None, noise: NoiseConfig | None = None,
                 max_episode_steps: int = MAX_EPISODE_STEPS, settle_time: float = 0.2,
                 n_obstacles: tuple[int, int] | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.sensor_noise = bool(sensor_noise)
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.camera_enabled = bool(camera)
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.fisheye = bool(fisheye)
        self.physics_cfg = config_block(PhysicsConfig, physics, "physics")
        self.skin_cfg = config_block(SkinConfig, skin, "skin")
        self.suction_cfg = config_block(SuctionConfig, suction, "suction")
        self.noise_cfg = config_block(NoiseConfig, noise, "noise")
        self.max_episode_steps = int(max_episode_steps)
        self.settle_time = float(settle_time)
        self.n_obstacles = None if n_obstacles is None else (int(n_obstacles[0]), int(n_obstacles[1]))
        self.observation_space = _obs_space()
        self.action_space = _action_space()
        self.n_substeps = int(round(CONTROL_DT / self.physics_cfg.timestep))
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.scene: Scene | None = None
        self._skip_camera = False
        self._visible_objects = None   # a VisibleObjects once enable_perception asked for it
        self.judge = EpisodeJudge()
        self.monitor = self.judge.monitor
        self.timing = {"physics": 0.0, "sensors": 0.0, "render": 0.0, "steps": 0, "frames": 0}
        self.renderers = EnvRenderers(self.render_size, self.fisheye, self.timing)

    # ----------------------------------------------------------------------------------
    # Model lifecycle
    # ----------------------------------------------------------------------------------
    def _build(self, scene: Scene) -> None:
        self.renderers.close()
        w, h = self.render_size
        xml = build_mjcf(scene, self.physics_cfg, offscreen_size=(max(w, CAMERA_SIZE), max(h, CAMERA_SIZE)),
                         weld_solref=self.suction_cfg.weld_solref)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.scene = scene
        self.obj_names = [f"obj{i}" for i in range(len(scene.objects))]
        self.obj_kinds = [p.kind for p in scene.objects]
        self.obj_cells = [p.cell for p in scene.objects]
        self.obj_body = np.array([m.body(n).id for n in self.obj_names])
        self.obj_qadr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self.obj_body])
        self.obj_vadr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in self.obj_body])
        self.ee_body = m.body("ee").id
        self.ee_qadr = np.array([m.joint(n).qposadr[0] for n in ("ee_x", "ee_y", "ee_z", "ee_yaw")])
        self.sensors = ContactSensors(m, self.skin_cfg)
        half = np.array([p.spec.half_extents for p in scene.objects])
        self.suction = Suction(m, [p.spec.shape for p in scene.objects], half, self.suction_cfg)
        self._body_label = {int(b): n for b, n in zip(self.obj_body, self.obj_names)}
        for gname in ("wall_left", "wall_right", "wall_back", "ceiling", "floor"):
            self._body_label.setdefault(int(m.geom(gname).bodyid[0]), "world")
        self._ext_option = mujoco.MjvOption()
        self._ext_option.geomgroup[3] = 0  # hide the ceiling in external views

    def close(self) -> None:
        """Release the renderers (GL contexts)."""
        self.renderers.close()
        if self._visible_objects is not None:
            self._visible_objects.close()

    def enable_perception(self, keys) -> None:
        """Add the perception keys ``keys`` (of :data:`forcediff.schema.PERCEPTION_KEYS`) to
        every observation from now on (:func:`forcediff.sim.visibility.perception_for`); the
        rollout loop calls it for an agent that reads them. Skipped with the camera."""
        from forcediff.sim.visibility import perception_for

        self._visible_objects = perception_for(self, keys, self._visible_objects)

    # ----------------------------------------------------------------------------------
    # gymnasium API
    # ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Build ``seed``'s scene (:func:`~forcediff.sim.scene.sample_scene`), put the TCP
        at HOME_POSE, settle the objects and return (obs, info). Same seed, same obs.

        ``options={"scene": Scene}`` uses a given scene (its seed still seeds the noise).
        """
        super().reset(seed=seed)
        options = options or {}
        if "scene" in options:
            scene = options["scene"]
        else:
            if seed is None:
                seed = int(self.np_random.integers(0, 2**31 - 1))
            scene = sample_scene(seed, n_obstacles=self.n_obstacles)
        self._noise_rng = np.random.default_rng(np.random.SeedSequence([int(scene.seed), 1]))
        self._build(scene)
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        self.suction.reset(d)
        home = np.array([*HOME_POSE[0:3], quat_to_yaw(HOME_POSE[3:7])])
        self._setpoint = home.copy()
        self._target = home.copy()
        self._command = False
        d.ctrl[:] = home
        mujoco.mj_forward(m, d)
        for _ in range(int(round(self.settle_time / m.opt.timestep))):
            mujoco.mj_step(m, d)
        self._step_count = 0
        self._skip_camera = False
        self.release_watch = ReleaseWatch()
        self._last_clipped = False
        self.sensors.reset_period()
        for _ in range(self.n_substeps):
            mujoco.mj_step(m, d)
            self.sensors.accumulate(d, self._held_body())
        obs, true = self._observe()
        status = self.judge.start(obs)  # the episode cannot start on an impossible reading
        return obs, self._info(status, true)

    @property
    def _outcome(self) -> Outcome:
        return self.judge.outcome

    def step(self, action):
        """Execute one 0.1 s control step; returns (obs, reward, terminated, truncated, info)."""
        if self.data is None:
            raise RuntimeError("call reset() before step()")
        if self._outcome != Outcome.RUNNING:
            raise RuntimeError(f"episode already ended with outcome '{self._outcome.value}'; "
                               "call reset()")
        target, command = self._parse_action(action)
        t_cmd = self._step_count * CONTROL_DT
        release = self._command and not command and self.suction.state.held == 0
        if release:
            self.release_watch.released(t_cmd, at_home(self._tcp_pose()))
        self._target, self._command = target, command
        self._run_period(record=True)
        self._step_count += 1
        obs, true = self._observe()
        status = self.judge.measure(obs)
        succeeded = self._check_success()
        sim_time = self._step_count * CONTROL_DT
        terminated, truncated = self.judge.judge(status, succeeded, sim_time,
                                                 timeout_s=self.max_episode_steps * CONTROL_DT)
        reward = 1.0 if self._outcome == Outcome.SUCCESS else 0.0
        return obs, reward, terminated, truncated, self._info(status, true)

    def skip_camera_once(self) -> None:
        """Do not render the eye-in-hand camera for the next :meth:`step`'s observation: its
        ``obs["camera"]`` is None. Rendering changes neither the physics nor the sensor noise,
        so skipping a frame nobody reads changes nothing else; the rollout loop skips the frames
        the next chunk's observation history will not hold (:func:`forcediff.rollout.episode_loop`).
        :meth:`reset` always renders."""
        self._skip_camera = True

    def render(self):
        """External view (``render_camera``: "overhead" or "front"), (H, W, 3) uint8."""
        if self.data is None:
            raise RuntimeError("call reset() before render()")
        return self.render_view(self.render_camera)

    def render_view(self, camera: str = "overhead") -> np.ndarray:
        """Render a named camera of the model ("overhead", "front", "eye_in_hand") at
        ``render_size``, ceiling hidden except for the eye-in-hand view."""
        opt = None if camera == "eye_in_hand" else self._ext_option
        return self.renderers.view(self.model, self.data, camera, opt)

    # ----------------------------------------------------------------------------------
    # Internals
    # ----------------------------------------------------------------------------------
    def _parse_action(self, action) -> tuple[np.ndarray, bool]:
        """The drive target and suction command of ``action`` (:func:`parse_action`)."""
        target, command, self._last_clipped = parse_action(action)
        return target, command

    def _held_body(self) -> int:
        h = self.suction.state.held
        return int(self.obj_body[h]) if h >= 0 else -1

    def _run_period(self, record: bool) -> None:
        import time

        m, d = self.model, self.data
        dt = m.opt.timestep
        max_step = np.array([MAX_LIN_SPEED * dt] * 3 + [MAX_YAW_SPEED * dt])
        min_step = -max_step
        self.sensors.reset_period()
        t_phys = t_sens = 0.0
        for _ in range(self.n_substeps):
            t0 = time.perf_counter()   # below: np.clip's arithmetic without its Python wrapper
            self._setpoint += np.minimum(np.maximum(self._target - self._setpoint, min_step), max_step)
            d.ctrl[:] = self._setpoint
            self.suction.step(d, self._command, dt)
            mujoco.mj_step(m, d)
            t1 = time.perf_counter()
            self.sensors.accumulate(d, self._held_body())
            t2 = time.perf_counter()
            t_phys += t1 - t0
            t_sens += t2 - t1
        if record:
            self.timing["physics"] += t_phys
            self.timing["sensors"] += t_sens
            self.timing["steps"] += 1

    def _tcp_pose(self) -> np.ndarray:
        q = self.data.qpos[self.ee_qadr]
        return np.concatenate([q[0:3], canonicalize_quat(yaw_to_quat(q[3]))])

    def _tilts(self) -> np.ndarray:
        """Angle (rad) between each object's z axis and the vertical."""
        zz = self.data.xmat[self.obj_body][:, 8]
        return np.arccos(np.clip(zz, -1.0, 1.0))

    def _camera(self) -> np.ndarray:
        """The eye-in-hand image (zeros when ``camera=False``), (128, 128, 3) uint8."""
        if not self.camera_enabled:
            return np.zeros(OBS_FIELDS["camera"].shape, np.uint8)
        return self.renderers.camera(self.model, self.data)

    def _observe(self) -> tuple[dict, dict]:
        wrench, tactile = self.sensors.period_means()
        true = {"wrench": wrench, "tactile": tactile}
        pressure = self.suction.state.pressure
        if self.sensor_noise:
            nc, rng = self.noise_cfg, self._noise_rng
            wrench = wrench + rng.normal(0, 1, 6) * np.r_[[nc.wrench_force] * 3, [nc.wrench_torque] * 3]
            tactile = tactile + rng.normal(0, nc.tactile, tactile.shape)
            pressure = pressure + rng.normal(0, nc.pressure)
        skip, self._skip_camera = self._skip_camera, False
        obs = {
            "camera": None if skip else self._camera(),
            "tactile": tactile.astype(np.float32),
            "wrench": wrench.astype(np.float32),
            "tcp_pose": self._tcp_pose().astype(np.float32),
            "pressure": np.array([pressure], dtype=np.float32),
        }
        if self._visible_objects is not None:
            obs["visible_objects"] = None if skip else self._visible_objects(self)
        return obs, true

    def _check_success(self) -> bool:
        v = self.data.qvel[self.obj_vadr[0]:self.obj_vadr[0] + 3]
        xy = self.data.xpos[self.obj_body[0], 0:2]
        return self.release_watch.check(float(np.linalg.norm(v)), xy, self.suction.state.held == 0)

    def privileged(self) -> dict:
        """Ground-truth state for experts and analysis (see the module docstring)."""
        return privileged_state(self)

    def _info(self, status, true: dict) -> dict:
        priv = self.privileged()
        priv["wrench_true"] = true["wrench"]
        priv["tactile_true"] = true["tactile"]
        return {
            "outcome": self._outcome.value,
            "impulse": status,
            "success_time": self.release_watch.success_time,
            "sim_time": self._step_count * CONTROL_DT,
            "privileged": priv,
            "clipped": self._last_clipped,
            "step": self._step_count,
        }


assert N_TAXELS == 49 and EPISODE_TIMEOUT_S == 120.0


def privileged_state(env: "CabinetEnv") -> dict:
    """Ground-truth state of ``env`` for experts and analysis (see the module docstring):
    :meth:`CabinetEnv.privileged`."""
    d = env.data
    xyz = d.xpos[env.obj_body].copy()
    quat = d.xquat[env.obj_body]
    yaw = quat_to_yaw(quat_wxyz_to_xyzw(quat))   # (n,), element by element as one array
    held = env.suction.state.held
    t_pose = np.concatenate([xyz[0], quat_wxyz_to_xyzw(quat[0])])
    contacts = {}
    for b, f in env.sensors.last_ee_contacts:
        name = env._body_label.get(b, "world")
        contacts[name] = contacts.get(name, 0.0) + f
    return {
        "names": list(env.obj_names),
        "kinds": list(env.obj_kinds),
        "cells": list(env.obj_cells),
        "target_index": 0,
        "xyz": xyz,
        "yaw": yaw,
        "tilt": env._tilts(),
        "target_pose": t_pose,
        "target_held": held == 0,
        "held_object": None if held < 0 else env.obj_names[held],
        "pressure_true": float(env.suction.state.pressure),
        "setpoint": env._setpoint.copy(),
        "n_contacts": int(d.ncon),
        "ee_contacts": contacts,
        "scene_seed": env.scene.seed,
    }
