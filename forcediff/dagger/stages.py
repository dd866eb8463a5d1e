"""DAgger's training, evaluation and final stages, and :func:`run_dagger`, the rounds top to
bottom (see :mod:`forcediff.dagger.rounds` for the working folder and resumption)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from omegaconf import DictConfig, OmegaConf

from forcediff.dagger.record import check_settings
from forcediff.dagger.report import eval_folder, write_report
from forcediff.dagger.rounds import (
    EPOCH_STEPS,
    DaggerError,
    RoundState,
    Settings,
    _write_json,
    labeller_spec,
    prepare_buffer,
    rollout,
)

CHECKPOINT = Path("train") / "checkpoints" / "latest.pt"
"""A round's policy, relative to its folder: the last weights of its training."""
ROW_SUFFIX = "+dagger"
OUTCOMES = ("success", "excessive_force", "timeout")
SUMMARY_KEYS = ("n", *OUTCOMES, "failed_reactions")
"""What the final row keeps of the study's row beside its z-tests."""
BASE_ROUND = 0
"""``OUT/round_0/``: the base policy's evaluation on the tuning scenes (the rounds' curve starts there)."""


def training_overrides(s: Settings, k: int, buffer: Path, init_from: Path, run_dir: Path,
                       resume: bool) -> list[str]:
    """What round ``k``'s training changes in the composed training config: the grown buffer,
    every episode of it (whatever the outcome: a failed rollout's states are the ones to learn),
    the round's step budget and the current weights as a new run's start."""
    epochs = max(1, -(-s.steps_per_round // EPOCH_STEPS))
    return [f"run_dir={run_dir}", f"resume={str(resume).lower()}", f"task.dataset_path={buffer}",
            "task.n_demos=0", "task.n_val_demos=0", "task.only_successful=false",
            f"data.val_fraction={s.val_fraction}", f"training.num_epochs={epochs}",
            f"training.max_steps_per_epoch={-(-s.steps_per_round // epochs)}",
            f"training.lr_warmup_steps={s.lr_warmup_steps}", f"training.init_from={init_from}",
            "training.eval_every=null"]


def train_round(s: Settings, k: int, compose: Callable[[list[str]], DictConfig], buffer: Path,
                init_from: Path) -> dict:
    """Round ``k``'s training (:func:`forcediff.workspace.train.train`): a new run initialised
    from ``init_from``, or its own ``latest.pt`` resumed when a kill interrupted it."""
    from forcediff.workspace.train import train

    run_dir = RoundState(s.out, k).dir / "train"
    resume = (run_dir / "checkpoints" / "latest.pt").exists()
    t0 = time.perf_counter()
    train(compose(training_overrides(s, k, buffer, init_from, run_dir.resolve(), resume)))
    summary = json.loads((run_dir / "summary.json").read_text())
    return {"checkpoint": str(run_dir / "checkpoints" / "latest.pt"), "init_from": str(init_from),
            "resumed": resume, "global_step": summary["global_step"],
            "final_train_loss": summary["final_train_loss"], "best_val_loss": summary["best_val_loss"],
            "train_episodes": len(summary["train_episodes"]), "wall_s": time.perf_counter() - t0}


def evaluate_policy(s: Settings, checkpoint: Path, name: str, out: Path, first_scene: int, n_scenes: int,
                    env_spec: Mapping[str, Any]) -> dict:
    """``checkpoint`` on ``eval_seed(first_scene ..)`` with the project's evaluation
    (:func:`forcediff.workspace.evaluate.evaluate`, records kept on a rerun); the outcome counts."""
    import torch

    from forcediff.workspace.evaluate import checkpoint_jobs, evaluate

    jobs = checkpoint_jobs([str(checkpoint)], out, names=[name], device=s.device, seed=s.seed)
    t0 = time.perf_counter()
    threads = torch.get_num_threads()   # an in-process evaluation (workers=1) sets its own
    try:
        summary = evaluate(jobs, n_scenes, out, env=dict(env_spec), workers=s.workers,
                           max_steps=s.eval_max_steps, n_videos=0, resume=True, progress=s.progress,
                           first_scene=first_scene, figures=False, envs_per_worker=s.envs_per_worker)[name]
    finally:
        torch.set_num_threads(threads)
    return {"scenes": [first_scene, first_scene + n_scenes - 1], "n": summary["n"],
            **{o: summary[o] for o in OUTCOMES}, "success_rate": summary["success_rate"],
            "success_time_mean": summary["success_time_mean"],
            "failed_reactions": summary["failed_reactions"], "summary": str(out / "summary.json"),
            "wall_s": time.perf_counter() - t0}


def round_line(k: int, state: Mapping[str, Any]) -> str:
    """One line of round ``k``'s summary."""
    r, t = state["rollout"], state["train"]
    line = (f"round {k}: beta {r['beta']:g}, +{r['episodes']} episodes "
            f"({r['labelled_steps']} labelled steps, "
            f"{100 * r['operator_fraction']:.0f} % executed by the operator; outcomes {r['outcomes']}), "
            f"trained to step {t['global_step']} (loss {t['final_train_loss']:.4g})")
    e = state.get("evaluate")
    if e and e.get("n"):
        line += (f"; eval_seed {e['scenes'][0]}-{e['scenes'][1]}: success {e['success']}/{e['n']}, "
                 f"excessive force {e['excessive_force']}, timeout {e['timeout']}")
    return line


def final_row(s: Settings, ablation: str, final: Mapping[str, Any]) -> dict:
    """The final row ``<ablation>+dagger`` beside the study's ``<ablation>`` (its
    ``summaries.json``): two-proportion z-tests of success and excessive force."""
    from forcediff.analysis.stats import two_proportion_ztest

    row = {"row": ablation + ROW_SUFFIX, "reference": ablation, **final}
    ref_path = s.study_results / "summaries.json"
    ref = json.loads(ref_path.read_text()).get(ablation) if ref_path.exists() else None
    if ref is None:
        row["comparison"] = f"no row {ablation!r} in {ref_path}"
        return row
    row["comparison"] = {"study_summaries": str(ref_path), "study_n": ref["n"],
                         "reference_summary": {k: ref.get(k) for k in (*SUMMARY_KEYS, "checkpoint")}}
    for o in ("success", "excessive_force"):
        z = two_proportion_ztest(int(final[o]), int(final["n"]), int(ref[o]), int(ref["n"]))
        row["comparison"][o] = {"study": ref[o], "z": z.z, "p": z.p}
    return row


def run_dagger(s: Settings, train_cfg: DictConfig, compose: Callable[[list[str]], DictConfig],
               ablation: str, log: Callable[[str], None] = print, command: str = "") -> list[dict]:
    """The base policy's evaluation on the tuning scenes (round 0), every round, then the final
    evaluation and the report (:mod:`forcediff.dagger.report`, headed by ``command``); returns
    the rounds' states. Each stage is skipped when its round's state says done (see
    :mod:`forcediff.dagger.rounds`)."""
    if not s.base_checkpoint.exists():
        raise DaggerError(f"config key `base_checkpoint`: {s.base_checkpoint} does not exist (the policy "
                          "round 1 starts from: train it first, e.g. with the ablation study)")
    check_settings(s, train_cfg)
    env_spec = OmegaConf.to_container(train_cfg.task.env, resolve=True)
    labeller = labeller_spec(train_cfg)
    buffer = prepare_buffer(s)
    states, policy = [], s.base_checkpoint
    base = RoundState(s.out, BASE_ROUND)
    if s.evaluate_every_round and not base.done("evaluate"):
        base.mark("evaluate", evaluate_policy(s, policy, f"{ablation}_base", eval_folder(s.out, BASE_ROUND),
                                              s.eval_first_scene, s.eval_n_scenes, env_spec))
    if base.done("evaluate"):
        log(base_line(base.data["evaluate"]))
    for k in range(1, s.rounds + 1):
        st = RoundState(s.out, k)
        if not st.done("rollout"):
            st.mark("rollout", rollout(s, k, policy, env_spec, labeller, buffer))
        if not st.done("train"):
            st.mark("train", train_round(s, k, compose, buffer, policy))
        policy = st.dir / CHECKPOINT
        if s.evaluate_every_round and not st.done("evaluate"):
            name = f"{ablation}{ROW_SUFFIX}_round{k}"
            st.mark("evaluate", evaluate_policy(s, policy, name, eval_folder(s.out, k), s.eval_first_scene,
                                                s.eval_n_scenes, env_spec))
        _write_json(st.dir / "summary.json", {"round": k, **st.data})
        log(round_line(k, st.data))
        states.append({"round": k, **st.data})
    _write_json(s.out / "rounds.json", {"base": base.data, "rounds": states})
    if s.final_evaluation:
        final = evaluate_policy(s, policy, ablation + ROW_SUFFIX, eval_folder(s.out, None),
                                s.final_first_scene, s.final_n_scenes, env_spec)
        row = final_row(s, ablation, final)
        s.results.mkdir(parents=True, exist_ok=True)
        _write_json(s.results / "dagger.json", {"row": row, "base": base.data, "rounds": states})
        report = write_report(s.results, s.out, command, row, base.data, states, settings_lines(s))
        log(f"{row['row']} on eval_seed {final['scenes'][0]}-{final['scenes'][1]}: success "
            f"{final['success']}/{final['n']}, excessive force {final['excessive_force']}, timeout "
            f"{final['timeout']}; written to {s.results / 'dagger.json'} and {report}")
    return states


def base_line(e: Mapping[str, Any]) -> str:
    """One line of the base policy's evaluation on the tuning scenes."""
    return (f"round 0 (the base policy): eval_seed {e['scenes'][0]}-{e['scenes'][1]}: success "
            f"{e['success']}/{e['n']}, excessive force {e['excessive_force']}, timeout {e['timeout']}")


def settings_lines(s: Settings) -> list[str]:
    """What the report says about the run's settings (one sentence each)."""
    first, last = s.first_scene, s.first_scene + s.rounds * s.episodes_per_round - 1
    return [f"Base policy `{s.base_checkpoint}`, demonstrations `{s.base_buffer}`. {s.rounds} rounds of "
            f"{s.episodes_per_round} rollout episodes on training scenes `train_seed` {first}–{last}, "
            f"β (the probability that a chunk is the operator's) {', '.join(f'{b:g}' for b in s.betas)}, "
            f"{s.steps_per_round} optimiser steps a round. Tuning scenes after every round: `eval_seed` "
            f"{s.eval_first_scene}–{s.eval_first_scene + s.eval_n_scenes - 1}."]
