"""Beyond the paper, judged on the ablation study's scenes, in one resumable command:

    python experiments/beyond_study.py scale=desk          # after experiments/ablation_study.py scale=desk
    python experiments/beyond_study.py scale=desk only=evaluate:dropout:tactile
    python experiments/beyond_study.py scale=smoke n_scenes=2 max_steps=50
    python experiments/beyond_study.py --help               # the rows, the stages and every setting

Settings: conf/study/beyond.yaml; the study: forcediff/study/beyond.py (docs/study.md).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.study.cli import run_beyond  # noqa: E402

if __name__ == "__main__":
    run_beyond(sys.argv[1:], __file__)
