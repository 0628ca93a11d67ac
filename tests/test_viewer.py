"""`coko view`: the scene read from a run folder, the missing-viser error, and (slow) a headless
Chromium screenshot of the served page that must show the splats and both trajectories."""

import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import cv2
import numpy as np
import pytest

from cokoslam.geometry.trajectory_io import write_tum
from cokoslam.errors import BackendUnavailable
from cokoslam.gaussians.ply import write_ply
from cokoslam.viewer import AGENT_COLOURS, ViewerError, load_run_scene, start_viewer

SH_C0 = 0.28209479177387814
SPLAT_RED = np.array([1.0, 0.05, 0.05])


def make_run(root, n: int = 400, seed: int = 0):
    """Big, opaque, red Gaussians in a 2 m cube 3 m in front of the first camera, and two agents'
    keyframe paths walking towards it."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32) + np.float32([0, 0, 3])
    quats = np.tile(np.float32([1, 0, 0, 0]), (n, 1))
    log_scales = np.full((n, 3), np.log(0.12), np.float32)
    opacity_logits = np.full(n, 5.0, np.float32)
    f_dc = np.tile(((SPLAT_RED - 0.5) / SH_C0).astype(np.float32), (n, 1))
    run = root / "run"
    write_ply(run / "map.ply", means, quats, log_scales, opacity_logits, f_dc)
    (run / "trajectories").mkdir()
    for agent in (0, 1):
        poses = []
        for i in range(10):
            T = np.eye(4)
            T[:3, 3] = (0.5 * agent - 0.25, 0.0, 0.2 * i)
            poses.append(T)
        write_tum(run / "trajectories" / f"agent_{agent}.tum", [float(i) for i in range(10)], poses)
    return run


def test_scene_covariances_colours_and_trajectories(tmp_path):
    run = tmp_path / "run"
    half = np.sqrt(0.5)
    write_ply(run / "map.ply", np.zeros((2, 3)), np.array([[half, 0, 0, half], [0, 0, 0, 0]]),  # 90 deg about z; degenerate
              np.log(np.array([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]])), np.array([0.0, 100.0]), np.array([[0.0, 10.0, -10.0]] * 2))
    (run / "trajectories").mkdir()
    write_tum(run / "trajectories" / "agent_3.tum", [0.0, 1.0], [np.eye(4), np.eye(4)])
    (run / "trajectories" / "notes.txt").write_text("not a trajectory")
    scene = load_run_scene(run)
    np.testing.assert_allclose(scene.covariances[0], np.diag([4.0, 1.0, 9.0]), atol=1e-5)  # x and y swap under the rotation
    np.testing.assert_allclose(scene.covariances[1], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(scene.rgbs[0], [0.5, 1.0, 0.0])
    np.testing.assert_allclose(scene.opacities[:, 0], [0.5, 1.0])
    assert list(scene.trajectories) == [3] and scene.trajectories[3].shape == (2, 3)


def test_missing_run_or_map_is_a_viewer_error(tmp_path):
    with pytest.raises(ViewerError, match="does not exist"):
        load_run_scene(tmp_path / "nope")
    with pytest.raises(ViewerError, match="map.ply not found"):
        load_run_scene(tmp_path)


def test_without_viser_the_error_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "viser", None)  # `import viser` now raises ImportError
    with pytest.raises(BackendUnavailable, match=r"pip install coko-slam\[view\]"):
        start_viewer(make_run(tmp_path))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_http(url: str, process: subprocess.Popen, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"coko view exited with {process.returncode}")
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {seconds} s")


def colour_fraction(image_rgb: np.ndarray, colour, background, tolerance: float, min_alpha: float = 0.5) -> float:
    """Share of pixels within `tolerance` of `colour` blended over `background` with alpha in
    [min_alpha, 1]. The page fades the scene in: on a loaded machine chromium's virtual-time budget
    can end mid-fade (one CI run drew the red splats as (255, 58, 58), alpha ~0.8 over white)."""
    img = image_rgb.astype(np.float64)
    bg, c = np.asarray(background, np.float64), np.asarray(colour, np.float64)
    d = c - bg
    alpha = np.clip(((img - bg) @ d) / max(float(d @ d), 1e-9), min_alpha, 1.0)
    distance = np.linalg.norm(img - (bg + alpha[..., None] * d), axis=2)
    return float((distance < tolerance).mean())


@pytest.mark.slow
def test_browser_shows_the_splats_and_trajectories(tmp_path):
    pytest.importorskip("viser", reason="viser is not installed (pip install coko-slam[view])")
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("no chromium on PATH (Debian package chromium, ~400 MB installed, not installed by scripts/install-system-deps.sh)")
    run = make_run(tmp_path)
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    with open(tmp_path / "view.log", "w") as log:
        viewer = subprocess.Popen([sys.executable, "-m", "cokoslam", "view", str(run), "--port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_http(url, viewer, seconds=60)
        shot = tmp_path / "screenshot.png"
        # Software WebGL (SwiftShader): the page's WebGL2 renderer needs no GPU. Virtual time lets
        # the page load, receive the scene over the websocket and draw before the screenshot.
        subprocess.run(
            [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--user-data-dir={tmp_path / 'chromium-profile'}", "--window-size=800,600", "--hide-scrollbars",
             "--virtual-time-budget=20000", f"--screenshot={shot}", url],
            capture_output=True, timeout=180, check=False,
        )
        assert shot.is_file(), f"chromium wrote no screenshot (viewer log: {(tmp_path / 'view.log').read_text()})"
    finally:
        viewer.terminate()
        viewer.wait(timeout=30)
    image = cv2.imread(str(shot))[:, :, ::-1]
    assert image.shape == (600, 800, 3)
    background = image[5:40, 330:440].reshape(-1, 3).mean(0)  # a strip of empty canvas at the top
    red = colour_fraction(image, SPLAT_RED * 255, background, tolerance=60)
    assert red > 0.05, f"only {red:.1%} of the pixels show the red splats (background {background}); see {shot}"
    assert np.linalg.norm(background - SPLAT_RED * 255) > 100  # and the canvas around them is not red
    for agent in (0, 1):
        line = colour_fraction(image, AGENT_COLOURS[agent], background, tolerance=40)
        assert line * image.shape[0] * image.shape[1] > 100, f"agent {agent}'s trajectory is not visible; see {shot}"
