"""The numerics-sensitive tests once more under other kernels: ATen's portable (non-SIMD) code path and
3 torch threads, in a subprocess. An assertion that holds only for this CPU's rounding then fails here,
not on the next machine (a test may rely on exact floats only where exactness is guaranteed).

The subprocess collects only the files that mark tests ``numerics`` and keeps this run's ``-m`` selection: make
test reruns the numerics tests it runs itself (not the slow ones), make test-full all of them.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OTHER_KERNELS = {"ATEN_CPU_CAPABILITY": "default", "LOC_PIPELINE_TEST_THREADS": "3"}
NOT_KERNEL_SENSITIVE = [
    # which weights file a conf loads and the kinds the file records: no float compared
    "tests/test_matchers.py::test_bundled_weights_follow_the_candidates",
]
"""Tests in a module marked numerics as a whole that compare no kernel's output: left out of the second pass."""


def numerics_files(config) -> list[str]:
    """The test files under the configured test paths that mark tests ``numerics`` (pytestmark or a decorator)."""
    return sorted(str(path.relative_to(ROOT)) for folder in config.getini("testpaths")
                  for path in (ROOT / folder).glob("test_*.py") if "mark.numerics" in path.read_text())


@pytest.mark.skipif(os.environ.get("LOC_PIPELINE_KERNEL_PASS") == "1", reason="this is the other-kernel pass")
def test_numerics_tests_pass_under_other_kernels(request):
    env = {**os.environ, **OTHER_KERNELS, "LOC_PIPELINE_KERNEL_PASS": "1"}
    selection = request.config.getoption("markexpr")
    markers = f"numerics and ({selection})" if selection else "numerics"
    files = numerics_files(request.config)
    assert files, "no test file marks tests numerics"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", markers, *files,
           *(f"--deselect={test}" for test in NOT_KERNEL_SENSITIVE)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    tail = "\n".join(proc.stdout.splitlines()[-30:])
    if proc.returncode == pytest.ExitCode.NO_TESTS_COLLECTED:
        pytest.skip(f"-m {markers!r} selects no test")
    assert proc.returncode == 0, f"numerics tests ({markers}) fail with {OTHER_KERNELS}:\n{tail}\n{proc.stderr[-2000:]}"
    assert " passed" in proc.stdout, tail
    probe = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                           env=env, capture_output=True, text=True, timeout=120)
    assert probe.stdout.strip() == "DEFAULT", f"ATEN_CPU_CAPABILITY=default was not applied: {probe.stdout}"
