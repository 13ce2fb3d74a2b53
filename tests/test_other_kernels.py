"""The numerics-sensitive tests once more under other kernels: ATen's portable (non-SIMD) code path and
3 torch threads, in a subprocess. An assertion that holds only for this CPU's rounding then fails here,
not on the next machine (a test may rely on exact floats only where exactness is guaranteed).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OTHER_KERNELS = {"ATEN_CPU_CAPABILITY": "default", "LOC_PIPELINE_TEST_THREADS": "3"}


@pytest.mark.skipif(os.environ.get("LOC_PIPELINE_KERNEL_PASS") == "1", reason="this is the other-kernel pass")
def test_numerics_tests_pass_under_other_kernels():
    env = {**os.environ, **OTHER_KERNELS, "LOC_PIPELINE_KERNEL_PASS": "1"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "numerics", "tests"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    tail = "\n".join(proc.stdout.splitlines()[-30:])
    assert proc.returncode == 0, f"numerics tests fail with {OTHER_KERNELS}:\n{tail}\n{proc.stderr[-2000:]}"
    assert " passed" in proc.stdout, tail
    probe = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                           env=env, capture_output=True, text=True, timeout=120)
    assert probe.stdout.strip() == "DEFAULT", f"ATEN_CPU_CAPABILITY=default was not applied: {probe.stdout}"
