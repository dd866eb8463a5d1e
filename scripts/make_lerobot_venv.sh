#!/usr/bin/env bash
# A virtual environment in which LeRobot's own LeRobotDataset (lerobot 0.4.4, the newest for
# Python 3.11) reads forcediff's LeRobot exports; used by the slow test
# tests/test_data_convert_lerobot.py::test_export_loads_with_lerobots_own_dataset.
#
#   bash scripts/make_lerobot_venv.sh [VENV_DIR]        (default: .venv-lerobot)
#   FORCEDIFF_LEROBOT_PYTHON=.venv-lerobot/bin/python python -m pytest -m slow tests/test_data_convert_lerobot.py
#
# LeRobot pins its own torch: it is installed --no-deps beside the machine's torch (the venv
# sees the system site-packages, so torch is never reinstalled), then only the libraries its
# dataset code imports. Its video reader, torchcodec, needs the system's FFmpeg libraries.
set -euo pipefail
VENV="${1:-.venv-lerobot}"
PY="${PYTHON:-python3}"
if ! command -v ffmpeg >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    apt-get install -y -qq --no-install-recommends ffmpeg
  else
    echo "FFmpeg is missing: install it with the system's package manager (torchcodec needs it)" >&2
    exit 1
  fi
fi
"$PY" -m venv --system-site-packages "$VENV"
PIP=("$VENV/bin/python" -m pip install -q)
"${PIP[@]}" --no-deps "lerobot==0.4.4"
"${PIP[@]}" "datasets>=4.0,<5" "huggingface-hub>=0.34.2,<0.36" "draccus==0.10.0" "jsonlines>=4,<5" \
  "accelerate>=1.10,<2" "einops>=0.8,<0.9" "deepdiff>=7.0.1,<9" "termcolor>=2.4,<4" "av>=15,<16" "packaging>=24.2,<26" torchcodec \
  "diffusers>=0.34,<0.36"  # LeRobot's policies import diffusers; a newer one needs a newer huggingface-hub
"$VENV/bin/python" -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset; import torchcodec; print('lerobot', __import__('lerobot').__version__ if hasattr(__import__('lerobot'), '__version__') else '0.4.4', 'torchcodec', torchcodec.__version__)"
