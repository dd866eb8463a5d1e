"""Pre-train the policy's camera and tactile ResNet-18s on simulated frames and contacts:
``python experiments/pretrain_encoders.py [encoders=[camera]] [camera.steps=N] [out_dir=...]``.

The same command is installed as ``forcediff-pretrain``; the config is conf/pretrain.yaml, the
job forcediff/pretrain/job.py. Rerunning it resumes (data chunks and training states are kept
under ``work_dir``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's forcediff

from forcediff.pretrain.job import main  # noqa: E402

if __name__ == "__main__":
    main()
