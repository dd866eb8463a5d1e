"""What the replay buffer's episode checks cost, against the wall time of collecting the episode.

Collects ``--episodes`` scripted-expert demonstrations in the default simulator (camera on, as
collection records them; training seeds ``task.train_seed(i)``), then for each one times, over
``--repeats`` runs:

* the checks alone: ``schema.episode_value_problem`` for every key (ranges, unit quaternions)
  plus ``episode_record`` (the meta record's keys, cycles, depth, size);
* ``add_episode`` into a fresh buffer, as it is, and with the value checks switched off.

Prints one line per episode and the share of collection the checks take.

Usage: ``python experiments/benchmarks/bench_add_episode.py [--episodes 2 --repeats 20]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from forcediff.collect import DEFAULT_AGENT, build, make_agent
from forcediff.data import replay_buffer as rb
from forcediff.data.episode_record import episode_record
from forcediff.rollout import run_episode
from forcediff.schema import episode_value_problem
from forcediff.task import DEFAULT_ENV, train_seed


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _add_s(episode: dict, meta: dict, repeats: int, checks: bool) -> float:
    """Median time of ``add_episode`` into a fresh buffer (creation not timed)."""
    real = rb.episode_value_problem
    if not checks:
        rb.episode_value_problem = lambda key, values: None
    try:
        times = []
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(repeats):
                buf = rb.ReplayBuffer.create(Path(tmp) / f"b{r}.zarr")
                t0 = time.perf_counter()
                buf.add_episode(episode, meta)
                times.append(time.perf_counter() - t0)
                buf.close()
        return statistics.median(times)
    finally:
        rb.episode_value_problem = real


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    env = build(dict(DEFAULT_ENV))
    agent = make_agent(dict(DEFAULT_AGENT), env)
    shares = []
    for i in range(args.episodes):
        seed = train_seed(i)
        t0 = time.perf_counter()
        res = run_episode(env, agent, seed=seed, record=True)
        collect_s = time.perf_counter() - t0
        ep, meta = res.episode, res.meta
        def checks(ep=ep, meta=meta):
            return ([episode_value_problem(k, v) for k, v in ep.items()],
                    episode_record(meta, len(ep["action"])))

        checks_s = _median_s(checks, args.repeats)
        with_s = _add_s(ep, meta, args.repeats, checks=True)
        without_s = _add_s(ep, meta, args.repeats, checks=False)
        shares.append(checks_s / collect_s)
        print(f"seed {seed}: {len(ep['action'])} steps, {res.outcome.value}; collection "
              f"{collect_s:.2f} s; checks {checks_s * 1e3:.2f} ms "
              f"({100 * checks_s / collect_s:.3f} % of collection); add_episode "
              f"{with_s * 1e3:.1f} ms with checks, {without_s * 1e3:.1f} ms without", flush=True)
    env.close()
    print(f"checks / collection: max {100 * max(shares):.3f} %")


if __name__ == "__main__":
    main()
