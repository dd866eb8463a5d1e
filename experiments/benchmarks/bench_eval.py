"""Evaluation throughput: lockstep batches (``envs_per_worker=N``) against one episode at a time.

Every run evaluates the same policy on the same scenes (``eval_seed(0 .. n-1)``) through
:func:`forcediff.workspace.evaluate.evaluate` in the same process tree, one after the other:

* **reference**: ``eval.py workers=auto`` as it was before batched evaluation — one process per
  core, one thread each, one episode at a time, the camera rendered at every step, and none of
  the speed levers added since (each switched off: the dense product for tiny convolution maps,
  :class:`~forcediff.model.small_conv.SmallMapConv2d`; the split FiLM products,
  :attr:`~forcediff.model.unet.ConditionalUnet1D.split_film`; Mish by one exp,
  :attr:`~forcediff.model.activations.Mish.fast_enabled`; the simulator's contacts evaluated
  once per control period, :attr:`~forcediff.sim.sensors.ContactSensors.batch_periods`;
  idle cores given to the last worker,
  ``share_cores``; workers forked ready from the worker server,
  :func:`~forcediff.workers.start_worker_server`, instead of spawned; encoders without
  torchvision, whose import the reference's workers pay as they did): the run the throughput
  target is set against. Its workers leave without the interpreter's teardown, its summary
  needs no scipy and its simulator's substep loop skips contacts none of which is the
  end-effector's (levers without a switch, kept in the reference, which only makes it faster);
* **one at a time**: today's loop with every lever, one episode at a time;
* **batched**: ``workers=auto``, each worker steps ``N`` episodes in lockstep with one batched
  ``predict_action`` per chunk boundary (unread frames skipped); one run per ``N`` given.
* **simulator alone**: the same loop and workers with an agent that costs nothing (it holds the
  TCP where it is): the control steps per second no inference speed-up can exceed, an upper
  bound (holding still, the TCP touches nothing, so its physics is cheaper than in contact);
* **reference again**: the reference repeated last. A shared host's speed drifts by tens of
  per cent over minutes, so every ratio is taken against the mean of the two reference runs
  (which must give the same outcomes: the reference path is deterministic).

Reported: episodes per hour and control steps per second of each run and their ratios, the
outcome agreement per scene, and — before the runs — the first chunk of every scene from the real
environment, one episode at a time against all scenes in one batch (max |Δ| in normalised
action units). The policy is the network of ``scale=desk`` (two ResNet-18s, the camera at
64² cropped to 58², U-Net [128, 256, 512], DDIM 10, fp32) with seeded random weights and a
normaliser fitted on a synthetic episode, unless ``--checkpoint`` gives a trained one, which
then runs in the simulator stored in it (its training task's obstacles and physics), as in
``eval.py``. The machine's load average is printed beside every figure.

    python experiments/benchmarks/bench_eval.py [--scenes 40 --envs-per-worker 16 20 --max-steps 240]
        [--checkpoint PATH] [--workers auto]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe (software GL): one core per worker


BENCH_SEED = 0
"""Seed of the random benchmark policy's weights."""
DESK_POLICY = {"down_dims": [128, 256, 512], "camera_resize": [64, 64], "crop_size": [58, 58]}
"""The network of ``conf/scale/desk.yaml`` (its action_position only changes the target's units)."""


def bench_policy():
    """The desk network with seeded random weights, normaliser fitted on a synthetic episode (an
    untrained policy: its outcomes test agreement, not skill)."""
    import torch

    from forcediff.data.normalizer import Normalizer
    from forcediff.data.synthetic import synthetic_episode
    from forcediff.model.policy import make_policy

    torch.manual_seed(BENCH_SEED)
    policy = make_policy("small", {"wrench": True, "tactile": True}, **DESK_POLICY)
    policy.set_normalizer(Normalizer().fit(synthetic_episode(256, seed=BENCH_SEED)))
    return policy.eval()


def set_levers(on: bool) -> None:
    """Switch this process's speed levers that have a plain path on (today's path) or off (the
    reference): the inference levers, and the simulator's contacts evaluated per period
    (:attr:`~forcediff.sim.sensors.ContactSensors.batch_periods`; its envs are built in the
    same worker after this call)."""
    from forcediff.model.activations import Mish
    from forcediff.model.small_conv import SmallMapConv2d
    from forcediff.model.unet import ConditionalUnet1D
    from forcediff.sim.sensors import ContactSensors

    SmallMapConv2d.dense_enabled = ConditionalUnet1D.split_film = Mish.fast_enabled = bool(on)
    ContactSensors.batch_periods = bool(on)


def bench_agent(checkpoint: str | None = None, env=None, levers: bool = True):
    """The benchmark's :class:`~forcediff.agents.PolicyAgent` (built in every worker), with the
    speed levers on or off (:func:`set_levers`)."""
    from forcediff.agents import PolicyAgent
    from forcediff.workspace.export import load_policy

    set_levers(levers)
    if checkpoint:
        return PolicyAgent(load_policy(checkpoint), seed=0)
    return PolicyAgent(bench_policy(), seed=0)


class HoldAgent:
    """An agent that costs nothing: every chunk holds the current TCP pose, suction off."""

    name, version, n_obs_steps = "hold", "1", 1

    def __init__(self, env=None):
        pass

    def reset(self, seed):
        pass

    def act(self, obs_history, info):
        import numpy as np

        pose = np.asarray(obs_history["tcp_pose"][-1], np.float32)
        return np.tile(np.concatenate([pose, [0.0]]).astype(np.float32), (8, 1))


def env_spec_of(checkpoint: str | None):
    """The simulator a policy is evaluated in, as ``eval.py`` chooses it: the training task's env
    stored in ``checkpoint`` (its obstacle count and physics settings), else the default task."""
    from forcediff.task import DEFAULT_ENV
    from forcediff.workspace.evaluate import checkpoint_info, evaluation_env

    return evaluation_env(None, [checkpoint_info(checkpoint)]) if checkpoint else dict(DEFAULT_ENV)


def bench_env(spec, lengths: dict[int, int] | None = None, every_frame: bool = False):
    """The evaluation simulator built from ``spec`` (:func:`env_spec_of`).

    ``lengths`` (seed -> control steps, None: the task's 120 s): each scene's timeout is the
    length a recorded evaluation's episode had there, so that a random policy's runs have a
    trained policy's episode lengths (it may still end sooner, by force). ``every_frame``: the
    reference's simulator, the camera rendered at every step (without ``skip_camera_once`` the
    rollout loop cannot skip a frame), built in a worker that imports torchvision first, as
    every evaluation worker did while the encoders were torchvision's ResNet-18s (≈ 2 s a worker).
    """
    from forcediff.workspace.evaluate import build_spec

    if every_frame:
        import torchvision  # noqa: F401 - the reference's cost, not a use
    env = build_spec(spec)
    if every_frame:
        env.skip_camera_once = None
    if lengths:
        reset = env.reset

        def reset_with_recorded_length(*, seed=None, options=None):
            env.max_episode_steps = int(lengths[seed])
            return reset(seed=seed, options=options)

        env.reset = reset_with_recorded_length
    return env


def recorded_lengths(spec: str) -> dict[int, int]:
    """Scene seed -> control steps of one policy's episodes in an evaluation's episodes.csv,
    ``spec`` = ``PATH:POLICY`` (e.g. ``results/desk/episodes.csv:wrench_tactile``)."""
    import csv

    path, _, policy = spec.rpartition(":")
    rows = [r for r in csv.DictReader(open(path)) if r["policy"] == policy]
    if not rows:
        raise SystemExit(f"{path} holds no episodes of policy {policy!r}")
    return {int(r["seed"]): int(r["n_steps"]) for r in rows}


def first_chunk_agreement(agent_factory, n_scenes: int, env_spec) -> float:
    """max |Δ| (normalised action units) between each scene's first chunk alone and in one batch."""
    import torch

    from forcediff.rollout import ObsHistory
    from forcediff.schema import ACTION_KEY
    from forcediff.task import eval_seed

    env = bench_env(env_spec)
    single, batched = agent_factory(), agent_factory()
    hists, ref = [], []
    for i in range(n_scenes):
        seed = eval_seed(i)
        obs, info = env.reset(seed=seed)
        h = ObsHistory(single.n_obs_steps)
        h.reset(obs)
        hists.append(h.stacked())
        single.reset(seed)
        ref.append(single.act(hists[-1], info))
        batched.reset_slot(i, seed)
    got = batched.act_batch(list(range(n_scenes)), hists, [{}] * n_scenes)
    norm = single.policy.normalizer
    return max(float((norm.normalize(ACTION_KEY, torch.from_numpy(a))
                      - norm.normalize(ACTION_KEY, torch.from_numpy(b))).abs().max())
               for a, b in zip(ref, got))


def run(label: str, agent, n_scenes: int, out: Path, workers, envs_per_worker: int, max_steps: int,
        env=None, share_cores: bool = True, worker_server: bool = True) -> dict:
    from forcediff.analysis.records import read_records
    from forcediff.workers import pools_use_worker_server
    from forcediff.workspace.evaluate import PolicyJob, evaluate

    pools_use_worker_server(worker_server)

    job = PolicyJob("bench", out, agent,
                    {"checkpoint": "bench", "modalities": {"wrench": True, "tactile": True}})
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    evaluate([job], n_scenes, out, env=env, workers=workers, envs_per_worker=envs_per_worker,
             max_steps=max_steps, n_videos=0, progress=False, figures=False, share_cores=share_cores)
    wall = time.perf_counter() - t0
    recs = read_records(out)
    steps = sum(r.n_steps for r in recs)
    res = {"label": label, "wall_s": wall, "episodes_per_hour": 3600 * len(recs) / wall,
           "steps_per_s": steps / wall, "outcomes": {r.index: (r.outcome, r.n_steps) for r in recs},
           "load_before": load0, "load_after": os.getloadavg()[0]}
    print(f"{label}: {len(recs)} episodes, {steps} steps in {wall:.1f} s -> "
          f"{res['episodes_per_hour']:.0f} episodes/h, {res['steps_per_s']:.1f} steps/s "
          f"(load average {load0:.1f} -> {res['load_after']:.1f})", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--envs-per-worker", type=int, nargs="+", default=[16, 20],
                    help="one batched run per value (20 on 2 workers: all 40 scenes in one wave)")
    ap.add_argument("--workers", default="auto")
    ap.add_argument("--max-steps", type=int, default=240, help="cut episodes here (24 s of task time)")
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint instead of the random policy")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--skip-extra", action="store_true",
                    help="only the reference runs and the batched ones (no one-at-a-time with levers, "
                         "no simulator-alone run): for long episodes")
    ap.add_argument("--lengths-from", default=None, metavar="EPISODES_CSV:POLICY",
                    help="end each scene at the latest after the steps a recorded evaluation took "
                         "there (e.g. results/desk/episodes.csv:wrench_tactile); use with --max-steps 0")
    args = ap.parse_args()
    lengths = recorded_lengths(args.lengths_from) if args.lengths_from else None
    if lengths:
        from forcediff.task import eval_seed

        missing = [i for i in range(args.scenes) if eval_seed(i) not in lengths]
        if missing:
            raise SystemExit(f"{args.lengths_from} records no episode for scene(s) {missing[:5]} "
                             f"(of {len(missing)}); use --scenes {args.scenes - len(missing)} or fewer")
    max_steps = args.max_steps or None   # 0: no cut beyond the env's own timeout
    from forcediff.workers import start_worker_server

    start_worker_server()   # first thing, as eval.py does; the reference runs spawn, as before it

    import torch

    torch.set_num_threads(1)
    agent = functools.partial(bench_agent, args.checkpoint)
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; policy: "
          f"{args.checkpoint or 'desk network, random weights'}", flush=True)
    env_spec = env_spec_of(args.checkpoint)
    dmax = first_chunk_agreement(agent, min(args.scenes, 10), env_spec)
    print(f"first chunk, one episode vs one batch of the scenes: max |delta| = {dmax:.2e} (normalised units)",
          flush=True)
    ref_env = functools.partial(bench_env, env_spec, lengths, True)
    env = functools.partial(bench_env, env_spec, lengths)
    ref_agent = functools.partial(bench_agent, args.checkpoint, levers=False)
    with tempfile.TemporaryDirectory() as tmp:
        every = run("reference (one at a time, every frame, no lever)", ref_agent, args.scenes,
                    Path(tmp) / "every", args.workers, 1, max_steps, env=ref_env,
                    share_cores=False, worker_server=False)
        base = None if args.skip_extra else run("one at a time (every lever)", agent, args.scenes,
                                                Path(tmp) / "one", args.workers, 1, max_steps, env=env)
        batched = {n: run(f"batched (envs_per_worker={n})", agent, args.scenes, Path(tmp) / f"batched{n}",
                          args.workers, n, max_steps, env=env) for n in args.envs_per_worker}
        alone = None if args.skip_extra else run(
            "simulator alone (an agent that costs nothing)", HoldAgent, args.scenes,
            Path(tmp) / "alone", args.workers, 1, max_steps, env=env)
        again = run("reference again (the host's speed drifts: the ratios use the mean of both)",
                    ref_agent, args.scenes, Path(tmp) / "again", args.workers, 1, max_steps,
                    env=ref_env, share_cores=False, worker_server=False)
    if again["outcomes"] != every["outcomes"]:
        raise RuntimeError("the two reference runs disagree: the reference path is not deterministic")
    every = {**every, "wall_s": (every["wall_s"] + again["wall_s"]) / 2}
    for unit in ("episodes_per_hour", "steps_per_s"):
        every[unit] = (every[unit] + again[unit]) / 2
    n = len(every["outcomes"])

    def agree(x: dict, y: dict) -> tuple[int, int]:
        """Scenes with the same outcome, and with the same outcome and length."""
        return (sum(x["outcomes"][i][0] == y["outcomes"][i][0] for i in x["outcomes"]),
                sum(x["outcomes"][i] == y["outcomes"][i] for i in x["outcomes"]))

    runs = [("one_at_a_time", base), ("alone", alone)] + [(f"batched_n{k}", r) for k, r in batched.items()]
    ratios = {f"{key}_{unit}": run_[unit] / every[unit]
              for key, run_ in runs if run_ is not None for unit in ("episodes_per_hour", "steps_per_s")}
    agreement = {}
    if base is not None:
        print(f"\none at a time with every lever / reference: "
              f"{ratios['one_at_a_time_episodes_per_hour']:.2f}x episodes/h, "
              f"{ratios['one_at_a_time_steps_per_s']:.2f}x control steps/s")
        agreement["levers_vs_reference"] = agree(every, base)
    for k, bat in batched.items():
        alone_x = ""
        if base is not None:
            ratios[f"batching_n{k}"] = bat["episodes_per_hour"] / base["episodes_per_hour"]
            agreement[f"batched_n{k}_vs_one_at_a_time"] = agree(base, bat)
            alone_x = f" (batching alone {ratios[f'batching_n{k}']:.2f}x episodes/h)"
        else:
            agreement[f"batched_n{k}_vs_reference"] = agree(every, bat)
        print(f"batched N = {k} / reference: {ratios[f'batched_n{k}_episodes_per_hour']:.2f}x episodes/h, "
              f"{ratios[f'batched_n{k}_steps_per_s']:.2f}x control steps/s{alone_x}")
    if alone is not None:
        print(f"simulator alone / reference: {ratios['alone_steps_per_s']:.2f}x control steps/s "
              "(no faster inference can exceed this)")
    for key, (same, same_len) in agreement.items():
        print(f"outcome agreement, {key.replace('_', ' ')}: {same}/{n} scenes (same outcome and length: "
              f"{same_len}); the levers and batching change float rounding only")
    if args.json:
        Path(args.json).write_text(json.dumps({"first_chunk_max_delta": dmax, "reference": every,
                                               "reference_again": again, "one_at_a_time": base,
                                               "batched": {str(k): r for k, r in batched.items()},
                                               "alone": alone, "ratios": ratios, "agreement": agreement,
                                               "n": n}, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
