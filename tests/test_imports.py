"""Importing the packages changes nothing of the process: no environment variable, no log level. The commands set
up their own process (``loc_pipeline.runtime.cli.configure_process``), OpenMP's wait policy before torch or
pycolmap loads OpenMP. Each check runs in a fresh interpreter whose environment has no ``OMP_WAIT_POLICY``."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

IMPORTS = """
import json, logging, os, zlib
import cv2, h5py, pycolmap, torch  # first: OpenCV's loader sets LD_LIBRARY_PATH, which is not the packages' doing
env, level = dict(os.environ), pycolmap.logging.minloglevel
loggers = {name: logging.getLogger(name).level for name in ("", "loc_pipeline")}
import loc_pipeline, matchers, loc_pipeline.localize, matchers.training.evaluate
changed = sorted(k for k in set(env) | set(os.environ) if env.get(k) != os.environ.get(k))
print(json.dumps({"changed": changed, "pycolmap": [level, pycolmap.logging.minloglevel],
                  "loggers": [loggers, {name: logging.getLogger(name).level for name in loggers}]}))
"""

COMMAND = """
import json, os, runpy, sys

seen = {}


class Watch:
    def find_spec(self, name, path=None, target=None):
        if name in ("torch", "pycolmap"):
            seen.setdefault(name, os.environ.get("OMP_WAIT_POLICY"))


sys.meta_path.insert(0, Watch())
sys.argv = [MODULE, "--help"]
try:
    runpy.run_module(MODULE, run_name="__main__", alter_sys=True)
except SystemExit:
    pass
import pycolmap
print(json.dumps({"seen": seen, "minloglevel": pycolmap.logging.minloglevel}))
"""

COMMANDS = ["loc_pipeline.localize", "loc_pipeline.reconstruct", "loc_pipeline.report", "loc_pipeline.match",
            "loc_pipeline.extract", "loc_pipeline.dump", "loc_pipeline.bench", "loc_pipeline.bench.kernels",
            "loc_pipeline.bench.amp", "loc_pipeline.bench.scale"]
"""The commands that run OpenMP's threads (torch, pycolmap); ``loc_pipeline.datasets.download`` runs neither."""


def run_python(code: str) -> dict:
    """The last line that ``python -c code`` prints, as JSON, run from the repository without OMP_WAIT_POLICY."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.splitlines()[-1])


def test_importing_the_packages_changes_no_environment_variable_and_no_log_level():
    got = run_python(IMPORTS)
    assert got["changed"] == [], "importing the packages changed these environment variables"
    assert got["pycolmap"][1] == got["pycolmap"][0], "importing the packages changed pycolmap's log level"
    assert got["loggers"][1] == got["loggers"][0], "importing the packages changed a logger's level"


@pytest.mark.parametrize("module", COMMANDS)
def test_a_command_sets_the_openmp_wait_policy_before_openmp_loads(module):
    got = run_python(f"MODULE = {module!r}\n" + COMMAND)
    assert got["seen"] == {"torch": "PASSIVE", "pycolmap": "PASSIVE"}, \
        f"python -m {module}: OMP_WAIT_POLICY when torch and pycolmap were first imported"
    assert got["minloglevel"] == 2


def test_the_users_wait_policy_wins():
    code = ("import os; os.environ['OMP_WAIT_POLICY'] = 'ACTIVE'\n"
            "from loc_pipeline.runtime.cli import configure_process\nconfigure_process()\n"
            "import json; print(json.dumps(os.environ['OMP_WAIT_POLICY']))")
    assert run_python(code) == "ACTIVE"
