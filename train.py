"""Train a force-informed diffusion policy: ``python train.py +ablation=NAME [scale=smoke] [k=v ...]``.

NAME is one of baseline, wrench, tactile, wrench_tactile (which force modalities the policy
sees). Examples::

    python train.py +ablation=wrench_tactile scale=smoke          # minutes on a CPU
    python train.py +ablation=wrench_tactile                      # paper scale (GPU)
    python train.py -m +ablation=baseline,wrench,tactile,wrench_tactile seed=0,1,2
    torchrun --nproc_per_node=4 train.py +ablation=wrench_tactile # DDP
    python train.py +ablation=wrench run_dir=outputs/train/... resume=true

The same command is installed as ``forcediff-train``. Configs live in conf/ (checked against
forcediff/workspace/config.py); the loop is forcediff/workspace/train.py.
"""

from forcediff.cli.train import main

if __name__ == "__main__":
    main()
