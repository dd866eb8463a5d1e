"""Offscreen rendering beside torch: a process that renders can still import torch._dynamo."""

import importlib.util
import os
import subprocess
import sys

import pytest

RENDER_THEN_DYNAMO = (
    "from forcediff.sim import CabinetEnv\n"
    "env = CabinetEnv()\n"
    "obs, _ = env.reset(seed=0)\n"
    "assert obs['camera'].any()\n"
    "import torch._dynamo\n"        # what torch.compile and torch.profiler import, after GL
    "print('ok', 'triton._C.libtriton' in __import__('sys').modules)\n"
)


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is not installed")
def test_torch_dynamo_imported_after_the_first_render_does_not_crash():
    """Mesa's llvmpipe and triton each link an LLVM: loaded in that order the process dies of a
    segmentation fault; forcediff loads triton's library before its first GL context."""
    r = subprocess.run([sys.executable, "-c", RENDER_THEN_DYNAMO], capture_output=True, text=True,
                       env={**os.environ}, timeout=300)
    assert r.returncode == 0, f"exit {r.returncode}: {r.stderr[-2000:]}"
    assert r.stdout.split() == ["ok", "True"]
