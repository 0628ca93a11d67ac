"""Under CI=true, a skip for missing packaged weights or test data fails the test instead, and skips
for want of ../shared/data are listed in a summary."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

CONFTEST = Path(__file__).with_name("conftest.py")
TESTS = '''
import pytest

def test_needs_shared_data():
    pytest.skip("../shared/data not found: /nowhere")

def test_needs_dinov2_weights():
    pytest.skip("no DINOv2 weights on this machine: none")

def test_optional_backend():
    pytest.skip("needs a CUDA GPU")
'''


def _run(tmp_path: Path, ci: str | None) -> str:
    (tmp_path / "conftest.py").write_text(CONFTEST.read_text())
    (tmp_path / "test_skips.py").write_text(TESTS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfs", str(tmp_path)], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=120)
    return out.stdout


def test_required_resources_fail_under_ci_and_skip_elsewhere(tmp_path):
    ci = _run(tmp_path, "true")
    assert "1 failed" in ci and "2 skipped" in ci, ci
    assert "CI=true: a resource CI must have is missing" in ci and "no DINOv2 weights on this machine: none" in ci, ci
    assert "tests that did not run for want of ../shared/data" in ci and "test_skips.py::test_needs_shared_data" in ci, ci
    local = _run(tmp_path, None)
    assert "3 skipped" in local and "failed" not in local and "did not run for want" not in local, local
