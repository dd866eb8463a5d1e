"""On-policy correction (DAgger) with the operator as the labeller, every stage resumable:

    python experiments/dagger.py scale=desk +ablation=wrench_tactile      # or: forcediff-dagger ...
    python experiments/dagger.py scale=desk +ablation=wrench_tactile rounds=2 evaluate_every_round=false

Settings: conf/dagger.yaml; the rounds: forcediff/dagger/; docs/training.md ("DAgger").
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.dagger.cli import main  # noqa: E402

if __name__ == "__main__":
    main()
