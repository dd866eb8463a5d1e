"""The MuJoCo model of the cabinet, the end-effector and a scene's objects, generated as MJCF.

Geometry (cabinet frame, m): shelf floor z = 0, walls at y = ±0.19 and x = 0.53, ceiling at
z = 0.32, open front at x = 0. The floor continues in front of the opening, where a marked
goal region (:mod:`forcediff.task`) receives the retrieved target.

End-effector (one body, frame = TCP frame at the suction cup on the tip): a slender plate
2.5 cm thick (y) x 6 cm tall (z) x 25 cm long (x, from the tip back toward the wrist) with a
rounded nose (a vertical half-cylinder of radius 1.25 cm: it wedges between objects where a
flat tip jams on box corners), then a wrist mount (5 x 8 x 10 cm) standing for the flange and
arm; contacts on the mount reach the wrench but no skin. The eye-in-hand camera sits on top of
the tip looking into the cabinet.

Drive: slide x, y, z and a hinge yaw about the TCP, each with a force-limited position
actuator — a compliant Cartesian tracking like the arm's impedance controller (3000 N/m,
±50 N; 40 N·m/rad, ±8 N·m), joint damping near critical, gravity compensated (the arm
controller compensates its own weight).

Physics choices (see the ``sim`` README section):
  * timestep 5 ms, pyramidal friction cones, Newton solver, implicitfast integrator: faster
    than a 2 ms step with elliptic cones and stable under jam loads; speed matters because
    the expert simulates ahead.
  * objects at rest sleep (MuJoCo 4 sleeping islands, woken by any contact with an awake
    body; the end-effector never sleeps): a packed scene steps faster.
  * rendering: no shadows, no multisampling, 16-slice cylinders (software GL cost).
  * contact solimp "0.95 0.99 0.001" (stiff, least interpenetration between upright cans).
  * Coulomb friction (one coefficient: sliding pushes are governed by kinetic friction):
    floor and walls 0.25 (cardboard / painted aluminium on melamine laminate: kinetic
    0.2–0.3); object–object 0.2 (printed, lacquered cans and coated cardboard); end-effector
    0.1 (the skins are covered with a low-friction film, PTFE/nylon-like, 0.05–0.15). Geom
    priority makes each pair use the coefficient named here (floor/wall vs object: floor's;
    end-effector vs anything: the end-effector's).
"""

from __future__ import annotations

from dataclasses import dataclass

from forcediff.sim.scene import CABINET_DEPTH, CABINET_HEIGHT, CABINET_WIDTH, Scene
from forcediff.task import GOAL_CENTER, GOAL_HALF_SIZE, HOME_POSE

# End-effector geometry (TCP frame, m)
EE_THICKNESS: float = 0.025
EE_HEIGHT: float = 0.06
EE_LENGTH: float = 0.25
NOSE_RADIUS: float = EE_THICKNESS / 2
MOUNT_HALF: tuple[float, float, float] = (0.05, 0.025, 0.04)
"""Wrist mount half extents (x, y, z) behind the end-effector."""
CAMERA_POS: tuple[float, float, float] = (-0.01, 0.0, EE_HEIGHT / 2 + 0.008)
CAMERA_PITCH_DEG: float = 12.0
"""Camera tilted down by this angle."""
CAMERA_FOVY_DEG: float = 80.0


@dataclass
class PhysicsConfig:
    """Physics and drive parameters (SI units). Defaults as documented in the module."""

    timestep: float = 0.005
    cone: str = "pyramidal"
    iterations: int = 50
    ls_iterations: int = 10
    tolerance: float = 1e-7
    sleep: bool = True
    """Let objects at rest sleep (MuJoCo islands): cheaper steps; a touch wakes them."""
    sleep_tolerance: float = 1e-3
    """Velocity (m/s, rad/s) below which a resting object may fall asleep."""
    memory: str = "8M"
    """MuJoCo arena size (keeps lookahead snapshots small)."""
    friction_floor: float = 0.25
    friction_object: float = 0.2
    friction_ee: float = 0.1
    solimp: str = "0.95 0.99 0.001"
    solref: str = "0.01 1"
    kp_lin: float = 3000.0
    """Position gain of x/y/z, N/m."""
    f_max: float = 50.0
    """Force limit of each x/y/z actuator, N."""
    kp_yaw: float = 40.0
    """Yaw gain, N·m/rad."""
    tau_max: float = 8.0
    """Yaw torque limit, N·m."""
    ee_mass: float = 2.0
    """Moving mass of end-effector + mount, kg (0.8 plate, 1.2 mount)."""
    damping_lin: float = 150.0
    """x/y/z joint damping, N·s/m (≈ critical for 3000 N/m on 2 kg)."""
    damping_yaw: float = 4.5
    """Yaw joint damping, N·m·s/rad."""


def _rgba(c) -> str:
    return " ".join(f"{v:.3f}" for v in c)


def _object_xml(i: int, p, cfg: PhysicsConfig) -> str:
    k = p.spec
    hz = 0.5 * k.height
    if k.shape == "can":
        geom = f'type="cylinder" size="{k.radius:.5f} {hz:.5f}"'
    else:
        r = k.radius
        geom = f'type="box" size="{r:.5f} {r:.5f} {hz:.5f}"'
    import math

    qw, qz = math.cos(p.yaw / 2), math.sin(p.yaw / 2)
    return (f'<body name="obj{i}" pos="{p.x:.5f} {p.y:.5f} {hz:.5f}" quat="{qw:.6f} 0 0 {qz:.6f}">'
            f'<freejoint name="obj{i}_free"/>'
            f'<geom name="obj{i}_geom" {geom} mass="{k.mass}" rgba="{_rgba(k.rgba)}" '
            f'class="object"/></body>')


def build_mjcf(scene: Scene, cfg: PhysicsConfig | None = None,
               offscreen_size: tuple[int, int] = (640, 480),
               weld_solref: tuple[float, float] = (0.01, 1.0)) -> str:
    """MJCF text of the cabinet with ``scene``'s objects (body ``obj0`` is the target, then
    the obstacles in scene order) and the end-effector at HOME_POSE. (Long: one string
    template of the whole model, read top to bottom like the XML it writes.)"""
    cfg = cfg or PhysicsConfig()
    W, D, H = CABINET_WIDTH, CABINET_DEPTH, CABINET_HEIGHT
    t = 0.01  # wall thickness
    hy, hz = EE_THICKNESS / 2, EE_HEIGHT / 2
    plate_len = EE_LENGTH - NOSE_RADIUS
    mx, my, mz = MOUNT_HALF
    home = HOME_POSE
    import math

    pitch = math.radians(CAMERA_PITCH_DEG)
    # camera looks along +x tilted down; xyaxes: camera x = -y (right), camera y = up-ish
    cam_y = (math.sin(pitch), 0.0, math.cos(pitch))
    objects = "\n".join(_object_xml(i, p, cfg) for i, p in enumerate(scene.objects))
    gx, gy = GOAL_CENTER
    ghx, ghy = GOAL_HALF_SIZE
    lw = 0.004  # goal outline line half width
    goal_lines = "".join(
        f'<geom type="box" size="{sx} {sy} 0.0004" pos="{px} {py} 0.0004" class="visual" '
        f'rgba="0 0 0 1"/>'
        for sx, sy, px, py in ((ghx, lw, gx, gy + ghy), (ghx, lw, gx, gy - ghy),
                               (lw, ghy, gx + ghx, gy), (lw, ghy, gx - ghx, gy)))
    welds = "\n    ".join(
        f'<weld name="suction{i}" body1="ee" body2="obj{i}" active="false" '
        f'solref="{weld_solref[0]} {weld_solref[1]}"/>' for i in range(len(scene.objects)))
    ee_mass_plate = 0.4 * cfg.ee_mass
    ee_mass_mount = 0.6 * cfg.ee_mass
    return f"""
<mujoco model="forcediff_cabinet">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" cone="{cfg.cone}" solver="Newton" integrator="implicitfast"
          iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}"
          tolerance="{cfg.tolerance}" sleep_tolerance="{cfg.sleep_tolerance}">
    <flag sleep="{'enable' if cfg.sleep else 'disable'}"/>
  </option>
  <size memory="{cfg.memory}"/>
  <visual>
    <global offwidth="{offscreen_size[0]}" offheight="{offscreen_size[1]}"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <default>
    <geom solimp="{cfg.solimp}" solref="{cfg.solref}" condim="3"/>
    <default class="static">
      <geom friction="{cfg.friction_floor} 0.005 0.0001" priority="1" rgba="0.87 0.80 0.68 1"/>
    </default>
    <default class="object">
      <geom friction="{cfg.friction_object} 0.005 0.0001" priority="0"/>
    </default>
    <default class="ee">
      <geom friction="{cfg.friction_ee} 0.005 0.0001" priority="2" rgba="0.75 0.75 0.78 1"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
  <worldbody>
    <light name="shelf_light" pos="{D / 2} 0 {H - 0.02}" dir="0 0 -1" diffuse="0.5 0.5 0.5"
           castshadow="false" attenuation="1 0 0"/>
    <light name="room_light" pos="-0.6 0 0.8" dir="0.6 0 -0.8" diffuse="0.4 0.4 0.4"
           castshadow="false"/>
    <geom name="floor" type="plane" size="0.6 0.4 0.01" pos="{D / 2 - 0.15} 0 0" class="static"
          rgba="0.80 0.74 0.62 1"/>
    <geom name="wall_left" type="box" size="{D / 2 + t} {t / 2} {H / 2 + t}"
          pos="{D / 2 + t} {W / 2 + t / 2} {H / 2}" class="static"/>
    <geom name="wall_right" type="box" size="{D / 2 + t} {t / 2} {H / 2 + t}"
          pos="{D / 2 + t} {-W / 2 - t / 2} {H / 2}" class="static"/>
    <geom name="wall_back" type="box" size="{t / 2} {W / 2 + t} {H / 2 + t}"
          pos="{D + t / 2} 0 {H / 2}" class="static"/>
    <geom name="ceiling" type="box" size="{D / 2 + t} {W / 2 + t} {t / 2}"
          pos="{D / 2 + t} 0 {H + t / 2}" class="static" group="3"/>
    {goal_lines}
    <camera name="overhead" pos="{D / 2 - 0.1} 0 1.05" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <camera name="front" pos="-0.55 0.0 0.45" xyaxes="0 -1 0 0.55 0 0.835" fovy="50"/>
    <body name="ee" pos="0 0 0" gravcomp="1" sleep="never">
      <joint name="ee_x" type="slide" axis="1 0 0" damping="{cfg.damping_lin}" ref="0"/>
      <joint name="ee_y" type="slide" axis="0 1 0" damping="{cfg.damping_lin}"/>
      <joint name="ee_z" type="slide" axis="0 0 1" damping="{cfg.damping_lin}"/>
      <joint name="ee_yaw" type="hinge" axis="0 0 1" damping="{cfg.damping_yaw}" armature="0.01"/>
      <geom name="ee_plate" type="box" size="{plate_len / 2} {hy} {hz}"
            pos="{-NOSE_RADIUS - plate_len / 2} 0 0" class="ee" mass="{ee_mass_plate * 0.95}"/>
      <geom name="ee_nose" type="cylinder" size="{NOSE_RADIUS} {hz}" pos="{-NOSE_RADIUS} 0 0"
            class="ee" mass="{ee_mass_plate * 0.05}"/>
      <geom name="ee_mount" type="box" size="{mx} {my} {mz}" pos="{-EE_LENGTH - mx} 0 0"
            class="ee" rgba="0.35 0.35 0.38 1" mass="{ee_mass_mount}"/>
      <geom name="ee_cup" type="sphere" size="0.008" pos="-0.004 0 0" class="visual"
            rgba="0.2 0.2 0.25 1"/>
      <site name="tcp" pos="0 0 0" size="0.004"/>
      <camera name="eye_in_hand" pos="{CAMERA_POS[0]} {CAMERA_POS[1]} {CAMERA_POS[2]}"
              xyaxes="0 -1 0 {cam_y[0]:.5f} {cam_y[1]:.5f} {cam_y[2]:.5f}"
              fovy="{CAMERA_FOVY_DEG}"/>
    </body>
    {objects}
  </worldbody>
  <actuator>
    <position name="act_x" joint="ee_x" kp="{cfg.kp_lin}" forcerange="{-cfg.f_max} {cfg.f_max}"
              ctrlrange="-1 1"/>
    <position name="act_y" joint="ee_y" kp="{cfg.kp_lin}" forcerange="{-cfg.f_max} {cfg.f_max}"
              ctrlrange="-1 1"/>
    <position name="act_z" joint="ee_z" kp="{cfg.kp_lin}" forcerange="{-cfg.f_max} {cfg.f_max}"
              ctrlrange="-1 1"/>
    <position name="act_yaw" joint="ee_yaw" kp="{cfg.kp_yaw}"
              forcerange="{-cfg.tau_max} {cfg.tau_max}" ctrlrange="-3.2 3.2"/>
  </actuator>
  <equality>
    {welds}
  </equality>
  <keyframe>
    <key name="home" qpos="{home[0]} {home[1]} {home[2]} 0 {_free_qpos(scene)}"
         ctrl="{home[0]} {home[1]} {home[2]} 0"/>
  </keyframe>
</mujoco>
"""


def _free_qpos(scene: Scene) -> str:
    import math

    vals = []
    for p in scene.objects:
        hz = 0.5 * p.spec.height
        vals += [p.x, p.y, hz, math.cos(p.yaw / 2), 0.0, 0.0, math.sin(p.yaw / 2)]
    return " ".join(f"{v:.6f}" for v in vals)
