"""Open3D follows OMP_NUM_THREADS (cokoslam.threads): its oneTBB pool ignores the variable itself."""

import os
import subprocess
import sys

import pytest

from cokoslam.threads import omp_threads

PROBE = ("import sys; from cokoslam.threads import open3d, set_open3d_threads; o3d = open3d(); a = o3d.utility.get_max_threads(); "
         "set_open3d_threads(int(sys.argv[1])); print(a, o3d.utility.get_max_threads())")


def probe(env_threads: str | None, then: int) -> list[int]:
    """Open3D's limit in a fresh process with OMP_NUM_THREADS=env_threads (None: unset), and after set_open3d_threads(then)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    if env_threads is not None:
        env["OMP_NUM_THREADS"] = env_threads
    out = subprocess.run([sys.executable, "-c", PROBE, str(then)], env=env, capture_output=True, text=True, check=True, timeout=120)
    return [int(x) for x in out.stdout.split()]


@pytest.mark.parametrize(("value", "expected"), [("1", 1), (" 2 ", 2), ("0", 0), ("", 0), ("four", 0), ("-1", 0)])
def test_omp_threads_parses_the_variable(monkeypatch, value, expected):
    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert omp_threads() == expected


def default_threads() -> int:
    """Open3D's own default in a fresh process (this one may have limited it already)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    code = "import open3d; print(open3d.utility.get_max_threads())"
    return int(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, timeout=120).stdout)


def test_open3d_takes_the_limit_from_omp_num_threads_and_can_lift_it():
    assert probe("1", 0) == [1, default_threads()]


def test_open3d_keeps_its_default_without_the_variable_and_can_be_limited():
    assert probe(None, 1) == [default_threads(), 1]
