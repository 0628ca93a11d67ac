"""The CLI contract: one-line errors with exit code 2 and no traceback unless --debug."""

import subprocess
import sys

import pytest


def coko(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cokoslam", *args], capture_output=True, text=True, timeout=timeout)


def test_version_reports_native_backend():
    res = coko("--version")
    assert res.returncode == 0, res.stderr
    assert "coko-slam" in res.stdout and "cpu" in res.stdout


def test_config_error_is_one_line_exit_2():
    res = coko("config", "dump", "synthetic", "--set", "tracking.iteratons=3")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "tracking.iteratons" in lines[0]
    assert "Traceback" not in res.stderr


def test_debug_shows_traceback():
    res = coko("--debug", "config", "dump", "no_such_config")
    assert res.returncode != 0 and "Traceback" in res.stderr


def test_config_dump_applies_override():
    res = coko("config", "dump", "synthetic", "--set", "tracking.iterations=7")
    assert res.returncode == 0, res.stderr
    assert "iterations: 7" in res.stdout


@pytest.mark.parametrize("args", [("dataset", "info", "/nonexistent/dataset/folder")])
def test_dataset_error_exit_2(args):
    res = coko(*args)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: ") and "/nonexistent/dataset/folder" in res.stderr
    assert "Traceback" not in res.stderr


def test_synth_then_reuse_then_dataset_info(tmp_path):
    out = tmp_path / "scene"
    args = ("synth", str(out), "--agents", "2", "--frames", "6", "--size", "64x48", "--seed", "3", "--reuse")
    first = coko(*args)
    assert first.returncode == 0, first.stderr
    assert "wrote 2 agents x 6 frames" in first.stdout
    again = coko(*args)
    assert again.returncode == 0 and "reusing" in again.stdout
    info = coko("dataset", "info", str(out))
    assert info.returncode == 0, info.stderr
    assert "agents: 2" in info.stdout and "6 frames, 64x48" in info.stdout


def test_synth_bad_size_is_one_line_error(tmp_path):
    res = coko("synth", str(tmp_path / "x"), "--size", "64by48")
    assert res.returncode != 0 and "WIDTHxHEIGHT" in res.stderr
