"""What add_episode lets into a replay buffer: only physically possible values (the ranges the
safety monitor uses for sensor faults, unit quaternions) and JSON records with string keys."""

import numpy as np
import pytest

from forcediff.data.episode_record import MAX_RECORD_BYTES, MAX_RECORD_DEPTH
from forcediff.data.normalizer import Normalizer
from forcediff.data.replay_buffer import ReplayBuffer, ReplayBufferError
from forcediff.data.synthetic import synthetic_episode
from forcediff.safety import ImpulseMonitor
from forcediff.schema import (
    ALL_FIELDS,
    QUAT_NORM_TOLERANCE,
    SENSOR_KEYS,
    VALUE_RANGES,
    SchemaError,
)

KEYS = tuple(k for k in ALL_FIELDS if k != "camera")
T = 12


def _ep(seed=0):
    return synthetic_episode(T, seed=seed, keys=KEYS)


def _buffer(path):
    b = ReplayBuffer.create(path, keys=KEYS)
    b.add_episode(_ep(0), {"seed": 0})
    return b


@pytest.fixture
def buf(tmp_path):
    b = _buffer(tmp_path / "b.zarr")
    yield b
    b.close()


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One episode; the tests that use it only try writes that must be refused."""
    b = _buffer(tmp_path_factory.mktemp("values") / "b.zarr")
    yield b
    b.close()


def _set(key, step, index, value):
    def edit(ep):
        ep[key][(step, *np.atleast_1d(index))] = value
    return edit


def _quat(key, step, q):
    def edit(ep):
        ep[key][step, 3:7] = q
    return edit


IMPOSSIBLE = [  # (edit, what the error must say)
    (_set("wrench", 7, 0, 1e9),
     r"'wrench' step 7, component 0 = 1e\+09 N is outside the possible range \[-200, 200\]"),
    (_set("wrench", 3, 5, -41.0), r"'wrench' step 3, component 5 = -41"),
    (_set("tactile", 4, (1, 30, 2), -40.0), r"'tactile' step 4, component 1, 30, 2 = -40 N"),
    (_set("pressure", 0, 0, -150.0), r"'pressure' step 0, component 0 = -150 kPa"),
    (_set("pressure", 9, 0, 100.5), r"'pressure' step 9, component 0 = 100.5 kPa"),
    (_set("tcp_pose", 2, 1, 5.0), r"'tcp_pose' step 2, component 1 = 5 m"),
    (_quat("tcp_pose", 5, [0, 0, 0, 0]), r"'tcp_pose' step 5: quaternion .* has norm 0, not 1 ± 0.001"),
    (_quat("tcp_pose", 1, [0, 0, 0.8, 0.8]), r"'tcp_pose' step 1: quaternion .* norm 1.13"),
    (_quat("tcp_pose", 6, [0, 0, 0, 1.0 + 3 * QUAT_NORM_TOLERANCE]), r"'tcp_pose' step 6, component 6"),
    (_quat("tcp_pose", 6, [0, 0, 0, 1.0 - 3 * QUAT_NORM_TOLERANCE]),
     r"'tcp_pose' step 6: quaternion .* norm 0.997"),
    (_quat("action", 11, [0, 0, 0, 0]), r"'action' step 11: quaternion .* has norm 0"),
    (_set("action", 3, 0, -10.0), r"'action' step 3, component 0 = -10"),
    (_set("action", 8, 7, 3.0), r"'action' step 8, component 7 = 3 .*\[0, 1\]"),
]


@pytest.mark.parametrize("edit, match", IMPOSSIBLE)
def test_impossible_values_are_refused_naming_key_step_and_value(shared, edit, match):
    """Reproduction: a 1e9 N wrench sample or a zero quaternion was stored, and the normaliser
    then fitted a wrench scale of 2e-9 to every policy trained on the buffer."""
    ep = _ep(1)
    edit(ep)
    with pytest.raises(SchemaError, match=match):
        shared.add_episode(ep, {"seed": 1})
    assert shared.n_episodes == 1 and ReplayBuffer.open(shared.path).n_episodes == 1


def test_a_refused_episode_leaves_the_buffer_and_its_normaliser_as_they_were(buf):
    ep = _ep(1)
    ep["wrench"][7, 0] = 1e9
    with pytest.raises(SchemaError):
        buf.add_episode(ep, {"seed": 1})
    buf.add_episode(_ep(1), {"seed": 1})
    norm = Normalizer().fit(ReplayBuffer.open(buf.path))
    both = np.concatenate([_ep(0)["wrench"], _ep(1)["wrench"]]).astype(np.float64)
    np.testing.assert_allclose(norm.wrench_min.numpy(), both.min(0), rtol=1e-6)
    np.testing.assert_allclose(norm.wrench_max.numpy(), both.max(0), rtol=1e-6)


def test_the_buffer_and_the_monitor_share_one_definition_of_possible(buf):
    """Just inside each sensor range: stored and no fault; just outside: refused and a fault."""
    for key in SENSOR_KEYS:
        lo, hi = VALUE_RANGES[key]
        for bound, step_out in ((hi, 1.0), (lo, -1.0)):
            for offset, possible in ((0.0, True), (1e-2 * step_out, False)):
                ep = _ep(2)
                sample = ep[key][5]
                sample[...] = 0.0
                sample[..., 0] = bound[0] + offset
                sample = sample.copy()
                reading = {"wrench": np.zeros(6), "tactile": np.zeros((2, 49, 3)), "pressure": np.zeros(1)}
                reading[key] = sample
                fault = ImpulseMonitor().update(**reading).fault
                assert (fault is None) == possible, (key, bound[0] + offset, fault)
                if possible:
                    buf.add_episode(ep, {"seed": 2})
                else:
                    with pytest.raises(SchemaError, match=f"'{key}' step 5"):
                        buf.add_episode(ep, {"seed": 2})


def test_unit_quaternions_within_the_tolerance_are_stored(buf):
    """The tolerance is stated (QUAT_NORM_TOLERANCE = 1e-3): float32 rounding of a unit
    quaternion (~1e-7) and anything up to the bound are fine."""
    assert QUAT_NORM_TOLERANCE == 1e-3
    ep = _ep(3)
    ep["tcp_pose"][:, 3:7] *= np.float32(1.0 + 0.9 * QUAT_NORM_TOLERANCE)
    ep["action"][:, 3:7] *= np.float32(1.0 - 0.9 * QUAT_NORM_TOLERANCE)
    buf.add_episode(ep, {"seed": 3})
    np.testing.assert_array_equal(buf.get_episode(1)["tcp_pose"], ep["tcp_pose"])


@pytest.mark.parametrize("meta, match", [
    ({1: "a", "1": "b"}, r"key 1 of type int; record keys must be strings"),
    ({"agent": {"name": "x", 2: "y"}}, r"'agent' has the key 2 of type int"),
    ({"nested": [{"ok": 1}, {None: 0}]}, r"'nested\[1\]' has the key None"),
    ({"ratio": float("nan")}, r"'ratio' is nan \(JSON has no NaN"),
    ({"obj": object()}, r"'obj' is not JSON-serialisable"),
    ({"blob": "x" * (MAX_RECORD_BYTES + 1)}, r"bytes of JSON, more than 65536"),
    ({"length": True}, r"length=True but arrays have 12 steps"),
    ({"length": 3}, r"length=3 but arrays have 12 steps"),
    ([("seed", 1)], r"must be a dict with string keys, got list"),
])
def test_meta_that_is_not_a_json_record_is_refused(shared, meta, match):
    """Reproduction: ``{1: "a", "1": "b"}`` silently became ``{"1": "b"}``."""
    with pytest.raises(ReplayBufferError, match=match):
        shared.add_episode(_ep(4), meta)
    assert shared.n_episodes == 1


def test_self_referencing_and_very_deep_meta_are_one_clear_error(buf):
    """Reproduction: a meta that contains itself raised RecursionError."""
    meta = {"seed": 1}
    meta["me"] = meta
    with pytest.raises(ReplayBufferError, match=r"'me' contains itself \(a reference cycle\)"):
        buf.add_episode(_ep(5), meta)
    loop = [1]
    loop.append(loop)
    with pytest.raises(ReplayBufferError, match=r"'l\[1\]' contains itself"):
        buf.add_episode(_ep(5), {"l": loop})
    deep = v = []
    for _ in range(100_000):
        v.append([])
        v = v[0]
    with pytest.raises(ReplayBufferError, match=f"nested deeper than {MAX_RECORD_DEPTH} levels"):
        buf.add_episode(_ep(5), {"deep": deep})
    shared = {"x": 1}  # the same object twice is not a cycle
    buf.add_episode(_ep(5), {"a": shared, "b": shared, "t": (1, 2), "q": np.float32(0.5)})
    assert buf.episode_meta(1) == {"a": {"x": 1}, "b": {"x": 1}, "t": [1, 2], "q": 0.5, "length": T}
