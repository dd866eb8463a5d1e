"""Collect simulated demonstrations into a replay buffer.

    python experiments/collect_sim_demos.py n_demos=100 out=data/sim_demos.zarr
    python experiments/collect_sim_demos.py n_demos=10 workers=1 agent=oracle   # the scripted expert

Resumable: re-running tops the buffer up to ``n_demos`` (seeds already recorded or
discarded are skipped). Ctrl-C leaves a consistent buffer. Installed as ``forcediff-collect``;
settings: conf/collect.yaml.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from forcediff.cli.collect import main  # noqa: E402

if __name__ == "__main__":
    main()
