"""Train a force-informed diffusion policy: ``python train.py +ablation=NAME [scale=smoke] [k=v ...]``.

NAME is one of baseline, wrench, tactile, wrench_tactile (which force modalities the policy
sees). Examples::

    python train.py +ablation=wrench_tactile scale=smoke          # minutes on a CPU
    python train.py +ablation=wrench_tactile                      # paper scale (GPU)
    python train.py -m +ablation=baseline,wrench,tactile,wrench_tactile seed=0,1,2
    torchrun --nproc_per_node=4 train.py +ablation=wrench_tactile # DDP
    python train.py +ablation=wrench run_dir=outputs/train/... resume=true

Configs live in conf/ (checked against forcediff/workspace/config.py); the loop is
forcediff/workspace/train.py.
"""

import atexit
import os
import shutil
import sys
import tempfile

import hydra
from omegaconf import DictConfig

import forcediff.workspace.config  # noqa: F401  (registers the schema `train_schema` and the ablation group)


def _run_dir_overrides() -> None:
    """Single runs: ``run_dir=PATH`` is also Hydra's run directory (logs and .hydra/ beside the
    checkpoints). Under torchrun only rank 0 owns a run directory: the other ranks get a
    throw-away one (the driver hands them rank 0's) and write no .hydra/ files."""
    args = sys.argv[1:]
    if "-m" in args or "--multirun" in args or any(a.startswith("hydra.run.dir=") for a in args):
        return
    if int(os.environ.get("RANK", "0")) > 0:
        scratch = tempfile.mkdtemp(prefix=f"forcediff_rank{os.environ['RANK']}_")
        atexit.register(shutil.rmtree, scratch, ignore_errors=True)
        sys.argv += [f"hydra.run.dir={scratch}", "hydra.output_subdir=null"]
        return
    run_dir = [a.split("=", 1)[1] for a in args if a.startswith("run_dir=")]
    if run_dir and run_dir[-1] not in ("null", "None", ""):
        sys.argv.append(f"hydra.run.dir={run_dir[-1]}")


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from forcediff.workspace.train import train

    return train(cfg)


if __name__ == "__main__":
    _run_dir_overrides()
    main()
