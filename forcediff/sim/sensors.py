"""Force sensors of the simulated end-effector: the TCP wrench and the two tactile skins.

Both are computed from MuJoCo's contact forces (``mj_contactForce``) at every physics step
and averaged over the control period (the sensors' low-pass), see :class:`ContactSensors`.

Wrench (schema ``wrench``): the force and torque the environment exerts on the end-effector,
about the TCP, in the TCP frame — the sum over every contact on the end-effector body
(plate, nose *and* the wrist mount behind it, as joint torques would see them) and, while
suction holds an object, the held object's contacts with the rest of the world plus its
weight (the robot's dynamics compensation knows its own mass, not the payload's).

Tactile skin (schema ``tactile``, docs/conventions.md): a 6 x 6 cm patch at the distal end of each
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
        edge_tolerance: see the attribute.
        min_side_offset: a contact counts as on a side face only if |y_tcp| exceeds this, m
            (head-on nose contacts reach only the wrench).
    """

    pitch: float = 0.0086
    patch_size: float = 0.06
    distal_x: float = -0.004
    sigma: float = 0.01
    min_side_offset: float = 0.004
    edge_tolerance: float = 0.001
    """Contacts up to this far outside the patch edge still count (MuJoCo puts a face's
    contact points exactly on the plate's top and bottom edges, which the patch spans)."""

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


_NO_COM = np.zeros(3)
_NEXT = np.array([1, 2, 0])
_PREV = np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays (faster than np.cross on tiny inputs): component i is
    ``a[i+1] b[i+2] - a[i+2] b[i+1]``, the same two products and difference as np.cross."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


class ContactSensors:
    """Per-physics-step contact bookkeeping and per-control-period means.

    :meth:`accumulate` (once per physics step) only copies what the step's contacts leave in
    ``MjData`` (their forces from ``mj_contactForce``, frames and points, the TCP pose); the
    arithmetic runs over all of a period's contacts at once when its means (or the last
    step's contacts) are read. Every value is computed by the same operations on the same
    numbers as contact by contact, in the same order, so the results are bitwise those of a
    per-step evaluation (the sums are added step after step).

    Args:
        model: the compiled cabinet model (:mod:`forcediff.sim.mjcf`).
        skin: skin configuration.
    """

    batch_periods: bool = True
    """Evaluate a period's contacts in one pass when read (True) or each physics step's at once,
    contact arrays of one step at a time (False: the plain path, bitwise the same results,
    slower)."""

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
        self.reset_period()

    # ----------------------------------------------------------------------------------
    def reset_period(self) -> None:
        """Start a new averaging period."""
        self._wrench_sum = np.zeros(6)
        self._skin_pts: list[list[np.ndarray]] = [[], []]
        self._skin_f: list[list[np.ndarray]] = [[], []]
        self._n = 0
        self._last_ee: list[tuple[int, float]] = []
        self._clear_pending()

    def _clear_pending(self) -> None:
        # one row per physics step that adds to the sums: TCP position (3,), rotation (9,),
        # held body (-1: none), held body's centre of mass (3,)
        self._tcp: list[np.ndarray] = []
        self._rot: list[np.ndarray] = []
        self._held: list[int] = []
        self._held_com: list[np.ndarray] = []
        # one block per such step with contacts of ours: (row, force in the contact frame (k, 3),
        # contact frames (k, 9), points (k, 3), geom pairs (k, 2), end-effector flags (k, 2))
        self._blocks: list[tuple] = []
        self._last_row: int | None = None   # row of the latest step, when it had contacts

    def accumulate(self, data: mujoco.MjData, held_body: int = -1) -> None:
        """Add this physics step's contact forces to the period's sums.

        Args:
            data: MuJoCo data right after ``mj_step`` (contacts of the step just taken).
            held_body: body id of the object held by suction, or -1.
        """
        self._n += 1
        self._last_ee = []
        self._last_row = None
        ncon = data.ncon
        idx = None
        if ncon:
            contact = data.contact
            geom = contact.geom[:ncon]
            ee = self._is_ee[geom]  # (n, 2)
            if held_body < 0 and not np.count_nonzero(ee):
                return   # the common step: contacts, none of them the end-effector's
            sel = ee[:, 0] | ee[:, 1]
            if held_body >= 0:
                hb = self._geom_body[geom] == held_body
                held_c = (hb[:, 0] & ~ee[:, 1]) | (hb[:, 1] & ~ee[:, 0])
                sel = sel | held_c
            idx = np.flatnonzero(sel)
        if held_body < 0 and idx is None:
            return   # no contact at all: the step adds exactly zero to the sums
        if not self.batch_periods:
            self._add_step(data, idx, None if idx is None else geom[idx], None if idx is None else ee[idx],
                           held_body)
            return
        row = len(self._tcp)
        self._tcp.append(data.xpos[self.ee_body].copy())
        self._rot.append(data.xmat[self.ee_body].copy())
        self._held.append(held_body)
        self._held_com.append(data.xipos[held_body].copy() if held_body >= 0 else _NO_COM)
        if idx is not None and idx.size:
            k = idx.size
            f6 = np.empty((k, 6))
            for j, i in enumerate(idx.tolist()):
                mujoco.mj_contactForce(self.model, data, i, f6[j])
            self._blocks.append((row, f6[:, :3], contact.frame[idx], contact.pos[idx], geom[idx], ee[idx]))
            self._last_row = row

    def _add_step(self, data: mujoco.MjData, idx: np.ndarray | None, geom: np.ndarray | None,
                  ee: np.ndarray | None, held_body: int) -> None:
        """The plain path: this step's contacts ``idx`` (selected by :meth:`accumulate`, with
        their geom pairs and end-effector flags) added to the sums at once."""
        tcp = data.xpos[self.ee_body]
        R = data.xmat[self.ee_body].reshape(3, 3)
        force = np.zeros(3)
        torque = np.zeros(3)
        if idx is not None and idx.size:
            self._add_step_contacts(data, idx, geom, ee, held_body, tcp, R, force, torque)
        if held_body >= 0:
            w = np.array([0.0, 0.0, -GRAVITY * self.model.body_mass[held_body]])
            force += w
            torque += _cross(data.xipos[held_body] - tcp, w)
        self._wrench_sum[0:3] += R.T @ force
        self._wrench_sum[3:6] += R.T @ torque

    def _add_step_contacts(self, data, idx, geom, ee, held_body, tcp, R, force, torque) -> None:
        contact = data.contact
        k = idx.size
        f6 = np.empty((k, 6))
        for j, i in enumerate(idx.tolist()):
            mujoco.mj_contactForce(self.model, data, i, f6[j])
        frames = contact.frame[idx].reshape(k, 3, 3)
        f_w = np.einsum("kji,kj->ki", frames, f6[:, :3])  # force on geom2 (normal: geom1 -> geom2)
        body = self._geom_body[geom]
        pos = contact.pos[idx]
        other = np.where(ee[:, 0], body[:, 1], body[:, 0])   # the body an end-effector geom touches
        is_ee = ee[:, 0] | ee[:, 1]
        on2 = np.where(is_ee, ee[:, 1], body[:, 1] == held_body)
        f_w = np.where(on2[:, None], f_w, -f_w)
        ext = ~(is_ee & (other == held_body))
        force += f_w[ext].sum(axis=0)
        torque += _cross(pos[ext] - tcp, f_w[ext]).sum(axis=0)
        if not is_ee.any():
            return
        self._last_ee = list(zip(other[is_ee].tolist(), np.linalg.norm(f_w[is_ee], axis=1).tolist()))
        ee_geom = np.where(ee[:, 0], geom[:, 0], geom[:, 1])
        skin = is_ee & self._is_skin[ee_geom]
        if skin.any():
            self._add_skin((pos[skin] - tcp) @ R, f_w[skin] @ R)   # rows: R.T @ (p - tcp)

    @property
    def last_ee_contacts(self) -> list[tuple[int, float]]:
        """The latest physics step's end-effector contacts: (body touched, |force| N) each."""
        self._flush()
        return self._last_ee

    def _flush(self) -> None:
        """Turn the pending steps' contacts into the period's wrench sum and skin points."""
        if not self._tcp:
            return
        n = len(self._tcp)
        tcp = np.array(self._tcp)                      # (n, 3)
        rot = np.array(self._rot).reshape(n, 3, 3)     # rows: world -> TCP axes as columns
        held = np.array(self._held)
        force, torque = np.zeros((n, 3)), np.zeros((n, 3))
        if self._blocks:
            rows, f_c, frames, pos, geom, ee = zip(*self._blocks)
            step = np.repeat(np.array(rows), [len(f) for f in f_c])   # (K,) row of each contact
            f_c, pos, geom, ee = (np.concatenate(a) for a in (f_c, pos, geom, ee))
            frames = np.concatenate(frames).reshape(-1, 3, 3)
            f_w = np.einsum("kji,kj->ki", frames, f_c)  # force on geom2 (normal: geom1 -> geom2)
            body = self._geom_body[geom]
            other = np.where(ee[:, 0], body[:, 1], body[:, 0])   # the body an end-effector geom touches
            is_ee = ee[:, 0] | ee[:, 1]
            held_k = held[step]
            # the geom a force acts on: the end-effector's for its contacts, else the held object's
            on2 = np.where(is_ee, ee[:, 1], body[:, 1] == held_k)
            f_w = np.where(on2[:, None], f_w, -f_w)
            ext = np.flatnonzero(~(is_ee & (other == held_k)))   # ee <-> held object: inside the rigid pair
            self._add_by_step(force, torque, step[ext], f_w[ext], _cross(pos[ext] - tcp[step[ext]], f_w[ext]))
            self._skin_points(step, f_w, pos, geom, ee, is_ee, tcp, rot)
            if self._last_row is not None:
                last = (step == self._last_row) & is_ee
                self._last_ee = list(zip(other[last].tolist(), np.linalg.norm(f_w[last], axis=1).tolist()))
        holding = np.flatnonzero(held >= 0)
        if holding.size:
            w = np.zeros((holding.size, 3))
            w[:, 2] = -GRAVITY * self.model.body_mass[held[holding]]
            force[holding] += w
            torque[holding] += _cross(np.array(self._held_com)[holding] - tcp[holding], w)
        wrench = np.concatenate([np.einsum("sji,sj->si", rot, force),      # R.T @ f, step by step
                                 np.einsum("sji,sj->si", rot, torque)], axis=1)
        for w6 in wrench:
            self._wrench_sum += w6
        self._clear_pending()

    @staticmethod
    def _add_by_step(force, torque, step, f, tq) -> None:
        """force[s] += the sum of the rows ``f`` of step s (``step``: sorted), torque likewise.

        Rows are added one after the other, as ``sum(axis=0)`` adds the rows of a row-major
        array; but it sums 8 or more rows of a column-major one (``tq``, from :func:`_cross`)
        pairwise, so such steps' torques are summed that way, as one step's own sum was.
        """
        np.add.at(force, step, f)
        np.add.at(torque, step, tq)
        starts = np.flatnonzero(np.r_[True, step[1:] != step[:-1]])
        for a, b in zip(starts.tolist(), [*starts[1:].tolist(), len(step)]):
            if b - a >= 8:
                torque[step[a]] = np.zeros(3) + tq[a:b].sum(axis=0)

    def _skin_points(self, step, f_w, pos, geom, ee, is_ee, tcp, rot) -> None:
        """Keep the end-effector contacts that lie on a skin geom, in the TCP frame, step by
        step (the kernel's sums depend on each step's array layout)."""
        ee_geom = np.where(ee[:, 0], geom[:, 0], geom[:, 1])
        on_skin = np.flatnonzero(is_ee & self._is_skin[ee_geom])
        if not on_skin.size:
            return
        for part in np.split(on_skin, np.flatnonzero(np.diff(step[on_skin])) + 1):
            s = step[part[0]]
            self._add_skin((pos[part] - tcp[s]) @ rot[s], f_w[part] @ rot[s])   # rows: R.T @ (p - tcp)

    def _add_skin(self, p_tcp: np.ndarray, f_tcp: np.ndarray) -> None:
        """Keep the contacts (k, 3) TCP frame that lie on a patch, per side."""
        s = self.skin
        y = p_tcp[:, 1]
        half = s.patch_size / 2 + s.edge_tolerance
        on = ((np.abs(y) >= s.min_side_offset)
              & (np.abs(p_tcp[:, 0] - s.center_x) <= half)
              & (np.abs(p_tcp[:, 2]) <= half))
        for side, mask in ((LEFT, on & (y > 0)), (RIGHT, on & (y < 0))):
            if mask.any():
                self._skin_pts[side].append(p_tcp[mask][:, [0, 2]])
                self._skin_f[side].append(tcp_to_sensor(f_tcp[mask], side))

    # ----------------------------------------------------------------------------------
    def period_means(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free means over the steps accumulated since :meth:`reset_period`.

        Returns:
            wrench (6,) float64 (N, N·m, TCP frame) and tactile (2, 49, 3) float64 (N,
            sensor frames).
        """
        self._flush()
        n = max(self._n, 1)
        tactile = np.zeros((2, N_TAXELS, 3))
        for side in (LEFT, RIGHT):
            if self._skin_pts[side]:
                w = kernel_weights(np.concatenate(self._skin_pts[side]), self.skin)  # (k, 49)
                tactile[side] = w.T @ np.concatenate(self._skin_f[side])
        return self._wrench_sum / n, tactile / n
