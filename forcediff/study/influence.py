"""The ablation study's ``influence`` stage: the modality influence of every finished policy on
real observations of the demonstrations, cached per policy and weights in ``OUT/influence/``."""

from __future__ import annotations

import json
import os
from pathlib import Path

from forcediff.study.log import Log, say
from forcediff.study.plan import ABLATIONS, run_dir
from forcediff.study.resume import run_facts, train_status


def influence(opts: dict, dataset: Path, num_epochs: int, log: Log) -> None:
    """Modality influence of every finished policy, cached in OUT/influence/<name>.json."""
    import torch

    from forcediff.analysis.influence import modality_influence, observation_windows
    from forcediff.data.replay_buffer import ReplayBuffer
    from forcediff.workers import resolve_device
    from forcediff.workspace.export import load_policy

    todo = []
    for a in ABLATIONS:
        rd = run_dir(opts, a)
        st = train_status(rd, num_epochs)
        cache = opts["out"] / "influence" / f"{a}.json"
        digest = run_facts(rd, st).get("weights_digest") if st.done else None
        if not st.done or not opts["selection"].wants("influence", a):
            continue
        if cache.is_file() and json.loads(cache.read_text()).get("weights_digest") == digest:
            continue
        if st.archived:
            say(f"influence: {a} was trained in an earlier session without its influence; not computed")
            continue
        todo.append((a, rd / "checkpoints" / "latest.pt", cache, digest))
    if not todo:
        return

    def run():
        torch.set_num_threads(max(1, os.cpu_count() or 1))
        buf = ReplayBuffer.open(dataset, mode="r")
        try:
            obs = observation_windows(buf, opts["influence_windows"], seed=0)
        finally:
            buf.close()
        for a, ck, cache, digest in todo:
            rep = modality_influence(
                load_policy(ck, device=resolve_device(opts["device"])), obs, name=a, batch_size=16
            )
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({**rep.to_dict(), "weights_digest": digest}, indent=2) + "\n")

    log.timed(
        "influence",
        f"forcediff.analysis.influence.modality_influence on {opts['influence_windows']} "
        f"windows of {dataset} for {[t[0] for t in todo]}",
        run,
    )


def read_influence(opts: dict) -> dict:
    """{policy: InfluenceReport} of the cached influence of every policy that has one."""
    from forcediff.analysis.influence import InfluenceReport

    out = {}
    for a in ABLATIONS:
        p = opts["out"] / "influence" / f"{a}.json"
        if p.is_file():
            d = json.loads(p.read_text())
            d.pop("weights_digest", None)
            out[a] = InfluenceReport(**d)
    return out
