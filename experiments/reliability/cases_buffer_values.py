"""Episodes that cannot be true written to a replay buffer: sensor readings beyond what the
safety module counts as a fault (``forcediff.schema.VALUE_RANGES``, one definition for both),
TCP or action positions beyond 2 m, quaternions that are not unit (within
``schema.QUAT_NORM_TOLERANCE`` = 1e-3), suction commands outside [0, 1]; and per-episode
``meta`` records that JSON cannot hold as given (non-string keys, NaN, a reference cycle,
100,000 levels of nesting, megabytes).

*Refused cleanly*: ``add_episode`` raises ``SchemaError`` (values: naming the key, the step,
the component and the value) or ``ReplayBufferError`` (meta: naming the entry), and the buffer
keeps exactly its committed episodes. *Data lost*: the episode was stored — a 1e9 N wrench
sample once made the normaliser fit a wrench scale of 2e-9 to every policy trained on the
buffer; ``{1: "a", "1": "b"}`` became ``{"1": "b"}``; a self-referencing meta was a
``RecursionError`` (unclean).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _buffers import build, episode  # noqa: E402

from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError  # noqa: E402
from forcediff.schema import SchemaError  # noqa: E402

CLASS_NAME = "impossible episode values"


def _case(edit=None, meta=None, error=SchemaError, needle=""):
    def run() -> str:
        with tempfile.TemporaryDirectory() as tmp:
            path = build(Path(tmp) / "b.zarr")
            n = ReplayBuffer.open(path).n_episodes
            ep = episode(1)
            if edit is not None:
                edit(ep)
            buf = ReplayBuffer.open(path, mode="a")
            try:
                buf.add_episode(ep, meta() if callable(meta) else (meta or {"seed": 99}))
            except error as e:
                if needle not in str(e):
                    raise AssertionError(f"the error does not name {needle!r}: {e}") from e
            else:
                return "lost"
            finally:
                buf.close()
            return "fine" if ReplayBuffer.open(path).n_episodes == n else "lost"
    return run


def _set(key, index, value):
    return lambda ep: ep[key].__setitem__(index, value)


def _cycle():
    m = {"seed": 1}
    m["self"] = m
    return m


def _deep():
    root = v = []
    for _ in range(100_000):
        v.append([])
        v = v[0]
    return {"deep": root}


def cases():
    return [
        ("1e9 N wrench force", _case(_set("wrench", (7, 0), 1e9), needle="'wrench' step 7")),
        ("100 N·m wrench torque", _case(_set("wrench", (2, 4), 100.0), needle="'wrench' step 2")),
        ("40 N taxel", _case(_set("tactile", (3, 1, 20, 2), -40.0), needle="'tactile' step 3")),
        ("pressure below vacuum", _case(_set("pressure", (0, 0), -150.0), needle="'pressure' step 0")),
        ("TCP 10 m away", _case(_set("tcp_pose", (4, 0), 10.0), needle="'tcp_pose' step 4")),
        ("zero tcp_pose quaternion", _case(_set("tcp_pose", (5, slice(3, 7)), 0.0),
                                           needle="'tcp_pose' step 5")),
        ("tcp_pose quaternion of norm 1.13", _case(_set("tcp_pose", (6, slice(3, 7)), [0, 0, 0.8, 0.8]),
                                                   needle="norm 1.13")),
        ("tcp_pose quaternion of norm 0.997", _case(_set("tcp_pose", (6, slice(3, 7)), [0, 0, 0, 0.997]),
                                                    needle="norm 0.997")),
        ("zero action quaternion", _case(_set("action", (8, slice(3, 7)), 0.0), needle="'action' step 8")),
        ("action 10 m away", _case(_set("action", (1, 2), -10.0), needle="'action' step 1")),
        ("suction command 5", _case(_set("action", (2, 7), 5.0), needle="'action' step 2, component 7")),
        ("NaN wrench", _case(_set("wrench", (0, 1), np.nan), needle="'wrench'")),
        ("meta keys 1 and '1'", _case(meta={1: "a", "1": "b"}, error=ReplayBufferError, needle="key 1")),
        ("nested meta key of type int", _case(meta={"agent": {2: "x"}}, error=ReplayBufferError,
                                              needle="'agent'")),
        ("self-referencing meta", _case(meta=_cycle, error=ReplayBufferError, needle="contains itself")),
        ("meta nested 100,000 deep", _case(meta=_deep, error=ReplayBufferError, needle="nested deeper")),
        ("NaN in meta", _case(meta={"ratio": float("nan")}, error=ReplayBufferError, needle="'ratio'")),
        ("a 1 MB meta string", _case(meta={"blob": "x" * (1 << 20)}, error=ReplayBufferError,
                                     needle="bytes of JSON")),
        ("meta that is a list", _case(meta=[("seed", 1)], error=ReplayBufferError, needle="dict")),
    ]
