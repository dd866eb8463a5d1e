"""What ``predict_action``'s input checks cost against the chunk they guard (batch 1, desk config).

Builds the desk-scale policy (``conf/scale/desk.yaml``'s policy block, fp32, wrench + tactile
visible), then times, interleaved in rounds:

* a whole chunk: ``policy.predict_action(obs)`` at batch 1 (the checks included);
* the checks alone on the same observation: the schema check (shapes, dtypes, B >= 1), the
  tcp_pose quaternion norms and the visible inputs' value ranges
  (``forcediff.model.policy_checks``, ``forcediff.schema.check_values``), repeated 200 times a
  round.

Prints the medians and the checks' share of a chunk (the target is < 2 %).

Usage: ``python experiments/benchmarks/bench_input_checks.py [--rounds 7 --threads 2]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]


def desk_policy():
    from hydra import compose, initialize_config_dir

    import forcediff.workspace.config  # noqa: F401  (registers train_schema)
    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.workspace.checkpoint import build_policy

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["+ablation=wrench_tactile", "scale=desk"])
    torch.manual_seed(0)
    policy = build_policy(cfg.policy, {"wrench": True, "tactile": True})
    ep = synthetic_episode(64, seed=0)
    policy.set_normalizer(Normalizer().fit(ep))
    obs = {k: torch.from_numpy(ep[k][None, 10:12]).clone() for k in ("camera", "tactile", "wrench",
                                                                         "tcp_pose", "pressure")}
    return policy.eval(), obs


def checks(policy, obs) -> None:
    """The checks ``predict_action_sequence`` runs before any network (the same calls)."""
    from forcediff.model.policy import check_visible_values
    from forcediff.model.policy_checks import check_batch_size, check_quaternions
    from forcediff.schema import validate_obs_batch

    check_batch_size(validate_obs_batch(obs, policy.n_obs_steps, torch.Tensor), "predict_action")
    check_quaternions(obs["tcp_pose"], "predict_action: visible input ")
    check_visible_values(obs, policy.visible_keys)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    policy, obs = desk_policy()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        policy.predict_action(obs, generator=g)            # warm-up
        chunk, check = [], []
        for _ in range(a.rounds):
            t = time.perf_counter()
            policy.predict_action(obs, generator=g)
            chunk.append(time.perf_counter() - t)
            t = time.perf_counter()
            for _ in range(a.repeat):
                checks(policy, obs)
            check.append((time.perf_counter() - t) / a.repeat)
    c, k = statistics.median(chunk), statistics.median(check)
    print(f"predict_action batch 1, desk config: median chunk {c * 1e3:.1f} ms ({a.rounds} rounds, "
          f"{a.threads} threads)")
    print(f"input checks: median {k * 1e6:.0f} us = {100 * k / c:.2f} % of a chunk")


if __name__ == "__main__":
    main()
