"""Force sensors of the simulated end-effector: the TCP wrench and the two tactile skins.

Both are computed from MuJoCo's contact forces (``mj_contactForce``) at every physics step
and averaged over the control period (the sensors' low-pass), see :class:`ContactSensors`.

Wrench (schema ``wrench``): the force and torque the environment exerts on the end-effector,
about the TCP, in the TCP frame — the sum over every contact on the end-effector body
(plate, nose *and* the wrist mount behind it, as joint torques would see them) and, while
suction holds an object, the held object's contacts with the rest of the world plus its
weight (the robot's dynamics compensation knows its own mass, not the payload's).

Tactile skin (schema ``tactile``, DESIGN.md §1–2): a 6 x 6 cm patch at the distal end of each
side face with 7 x 7 taxels at 0.86 cm pitch. A real soft skin spreads a contact over
neighbouring taxels, while MuJoCo reports a box–box contact at a few points: so every
contact force whose point lies on a patch is spread over that patch's taxels with a
force-conserving Gaussian kernel (σ = 1 cm): taxel forces of a patch sum exactly to the
contact force on it; contacts outside the patches reach only the wrench. Sensor frames:
z = outward face normal (a press reads negative z), x = toward the wrist (−x_tcp),
y = z × x (up on the left sensor, down on the right); taxel i at row i // 7 (0 = top),
column i % 7 (0 = nearest the tip).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from forcediff.schema import LEFT, N_TAXELS, RIGHT, TAXEL_COLS, TAXEL_ROWS

GRAVITY = 9.81


@dataclass
class SkinConfig:
    """Tactile skin geometry and kernel (m).

    Attributes:
        pitch: taxel spacing, m.
        patch_size: side of the square patch, m (the 7x7 taxel centres span 6 pitches).
        distal_x: x_tcp of the patch's distal edge (the patch wraps the nose's flank).
        sigma: Gaussian spread of a contact over the taxels, m; 0 bins each contact onto its
            nearest taxel (a whole contact force on one taxel).
        min_side_offset: a contact counts as on a side face only if |y_tcp| exceeds this, m
            (head-on nose contacts reach only the wrench).
    """

    pitch: float = 0.0086
    patch_size: float = 0.06
    distal_x: float = -0.004
    sigma: float = 0.01
    min_side_offset: float = 0.004

    @property
    def center_x(self) -> float:
        return self.distal_x - self.patch_size / 2

    def taxel_xz(self) -> np.ndarray:
        """Taxel centres (49, 2) as (x_tcp, z_tcp), m, in schema order (row-major)."""
        i = np.arange(N_TAXELS)
        row, col = i // TAXEL_COLS, i % TAXEL_COLS
        x = self.center_x + (TAXEL_COLS - 1) / 2 * self.pitch - col * self.pitch
        z = (TAXEL_ROWS - 1) / 2 * self.pitch - row * self.pitch
        return np.stack([x, z], axis=-1)


def kernel_weights(points_xz: np.ndarray, cfg: SkinConfig) -> np.ndarray:
    """Force-conserving spread of point loads over one patch's taxels.

    Args:
        points_xz: (n, 2) contact points (x_tcp, z_tcp), m.

    Returns:
        (n, 49) weights, each row summing to 1.
    """
    taxels = cfg.taxel_xz()
    d2 = ((points_xz[:, None, :] - taxels[None, :, :]) ** 2).sum(-1)
    if cfg.sigma <= 0:
        w = np.zeros_like(d2)
        w[np.arange(len(d2)), d2.argmin(axis=1)] = 1.0
        return w
    w = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2 * cfg.sigma ** 2))
    return w / w.sum(axis=1, keepdims=True)


def tcp_to_sensor(f_tcp: np.ndarray, side: int) -> np.ndarray:
    """Rotate (..., 3) TCP-frame vectors into a sensor frame (x, y, z as in the schema)."""
    f = np.asarray(f_tcp)
    if side == LEFT:  # z = +y_tcp, x = -x_tcp, y = +z_tcp
        return np.stack([-f[..., 0], f[..., 2], f[..., 1]], axis=-1)
    return np.stack([-f[..., 0], -f[..., 2], -f[..., 1]], axis=-1)  # z = -y, x = -x, y = -z


class ContactSensors:
    """Per-physics-step contact bookkeeping and per-control-period means.

    Args:
        model: the compiled cabinet model (:mod:`forcediff.sim.mjcf`).
        skin: skin configuration.
    """

    def __init__(self, model: mujoco.MjModel, skin: SkinConfig | None = None):
        self.model = model
        self.skin = skin or SkinConfig()
        self.ee_body = model.body("ee").id
        names = ("ee_plate", "ee_nose", "ee_mount")
        self.ee_geoms = np.array([model.geom(n).id for n in names])
        self.skin_geoms = np.array([model.geom(n).id for n in ("ee_plate", "ee_nose")])
        self._is_ee = np.zeros(model.ngeom, dtype=bool)
        self._is_ee[self.ee_geoms] = True
        self._is_skin = np.zeros(model.ngeom, dtype=bool)
        self._is_skin[self.skin_geoms] = True
        self._geom_body = model.geom_bodyid.copy()
        self._f6 = np.zeros(6)
        self.reset_period()

    # ----------------------------------------------------------------------------------
    def reset_period(self) -> None:
        """Start a new averaging period."""
        self._wrench_sum = np.zeros(6)
        self._skin_pts: list[list[np.ndarray]] = [[], []]
        self._skin_f: list[list[np.ndarray]] = [[], []]
        self._n = 0
        self.last_ee_contacts: list[tuple[int, float]] = []

    def _contact_world_force(self, data, i: int, on_geom: int) -> np.ndarray:
        """World-frame force of contact i acting on geom ``on_geom`` (N)."""
        mujoco.mj_contactForce(self.model, data, i, self._f6)
        frame = data.contact.frame[i].reshape(3, 3)
        f = frame.T @ self._f6[:3]  # force on geom2 (normal points from geom1 to geom2)
        return f if data.contact.geom2[i] == on_geom else -f

    def accumulate(self, data: mujoco.MjData, held_body: int = -1) -> None:
        """Add this physics step's contact forces to the period's sums.

        Args:
            data: MuJoCo data right after ``mj_step`` (contacts of the step just taken).
            held_body: body id of the object held by suction, or -1.
        """
        self._n += 1
        ncon = data.ncon
        tcp = data.xpos[self.ee_body]
        R = data.xmat[self.ee_body].reshape(3, 3)
        force = np.zeros(3)
        torque = np.zeros(3)
        self.last_ee_contacts = []
        if ncon:
            g1 = data.contact.geom1[:ncon]
            g2 = data.contact.geom2[:ncon]
            b1, b2 = self._geom_body[g1], self._geom_body[g2]
            ee1, ee2 = self._is_ee[g1], self._is_ee[g2]
            rel = np.flatnonzero(ee1 | ee2)
            for i in rel:
                ee_g = g1[i] if ee1[i] else g2[i]
                other_b = b2[i] if ee1[i] else b1[i]
                f = self._contact_world_force(data, i, ee_g)
                p = data.contact.pos[i]
                self.last_ee_contacts.append((int(other_b), float(np.linalg.norm(f))))
                if self._is_skin[ee_g]:
                    self._add_skin(R.T @ (p - tcp), R.T @ f)
                if other_b == held_body:
                    continue  # internal to the rigid (end-effector + held object) pair
                force += f
                torque += np.cross(p - tcp, f)
            if held_body >= 0:
                for i in np.flatnonzero(((b1 == held_body) & ~ee2) | ((b2 == held_body) & ~ee1)):
                    og = g1[i] if b1[i] == held_body else g2[i]
                    f = self._contact_world_force(data, i, og)
                    force += f
                    torque += np.cross(data.contact.pos[i] - tcp, f)
        if held_body >= 0:
            w = np.array([0.0, 0.0, -GRAVITY * self.model.body_mass[held_body]])
            force += w
            torque += np.cross(data.xipos[held_body] - tcp, w)
        self._wrench_sum[0:3] += R.T @ force
        self._wrench_sum[3:6] += R.T @ torque

    def _add_skin(self, p_tcp: np.ndarray, f_tcp: np.ndarray) -> None:
        s = self.skin
        y = p_tcp[1]
        if abs(y) < s.min_side_offset:
            return
        if abs(p_tcp[0] - s.center_x) > s.patch_size / 2 or abs(p_tcp[2]) > s.patch_size / 2:
            return
        side = LEFT if y > 0 else RIGHT
        self._skin_pts[side].append(np.array([p_tcp[0], p_tcp[2]]))
        self._skin_f[side].append(tcp_to_sensor(f_tcp, side))

    # ----------------------------------------------------------------------------------
    def period_means(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free means over the steps accumulated since :meth:`reset_period`.

        Returns:
            wrench (6,) float64 (N, N·m, TCP frame) and tactile (2, 49, 3) float64 (N,
            sensor frames).
        """
        n = max(self._n, 1)
        tactile = np.zeros((2, N_TAXELS, 3))
        for side in (LEFT, RIGHT):
            if self._skin_pts[side]:
                w = kernel_weights(np.array(self._skin_pts[side]), self.skin)  # (k, 49)
                tactile[side] = w.T @ np.array(self._skin_f[side])
        return self._wrench_sum / n, tactile / n
