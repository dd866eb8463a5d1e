"""The paper's force ablation study in one resumable command (the same as ``forcediff-study``):

    python experiments/ablation_study.py scale=desk             # 2-core desktop, hours, resumable
    python experiments/ablation_study.py scale=smoke            # 2-core CPU, <= 30 min
    python experiments/ablation_study.py scale=desk only=train:wrench_tactile \
        train.training.stop_after_epoch=2
    python experiments/ablation_study.py --help                 # the stages and every setting

Settings: conf/study/ablation.yaml; the study: forcediff/study/ (docs/study.md).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.study.cli import run  # noqa: E402

if __name__ == "__main__":
    run(sys.argv[1:], __file__)
