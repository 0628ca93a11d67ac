"""Camera-pose gradients through the transform-in-torch path (docs/conventions.md).

The cpu backend does not differentiate the viewmat. A tracker instead moves the Gaussians into
the camera frame in torch, means' = R means + t and quats' = q_cam * quats (wxyz Hamilton
product, q_cam the quaternion of R), and renders with an identity viewmat.
"""

from __future__ import annotations

import pytest
import torch

from cokoslam.rasterizer import Camera, RasterSettings, render


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions, broadcasting: [..., 4] x [..., 4] -> [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def _axis_angle_to_quat(omega: torch.Tensor) -> torch.Tensor:
    """[3] rotation vector -> [4] unit wxyz quaternion (differentiable; omega must be nonzero)."""
    angle = omega.norm()
    return torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * omega / angle])


def _quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = (q / q.norm()).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def _render_posed(scene, q_cw: torch.Tensor, t_cw: torch.Tensor, backend: str):  # noqa: ANN001, ANN202
    """Render `scene` from the world-to-camera pose (q_cw, t_cw) by transforming the Gaussians."""
    R = _quat_to_rotmat(q_cw)
    means = scene.means @ R.T + t_cw
    quats = _quat_mul(q_cw.expand_as(scene.quats), scene.quats)
    cam = scene.camera
    identity = Camera(torch.eye(4, dtype=scene.means.dtype), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    return render(means, quats, scene.scales, scene.opacities, scene.colors, identity, backend=backend)


def _unposed(make_scene, seed: int):  # noqa: ANN001, ANN202
    """A scene whose Gaussians are given in the camera frame of an identity viewmat."""
    return make_scene(200, 48, 36, seed=seed, dtype=torch.float64, posed=False)


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_transforming_gaussians_equals_rendering_with_viewmat(make_scene, backend: str) -> None:
    scene = make_scene(300, 48, 36, seed=1, dtype=torch.float64, posed=True)
    V = scene.camera.viewmat
    # Rotation matrix -> quaternion for this proper rotation (trace > -1 here).
    R = V[:3, :3]
    w = torch.sqrt(1 + R.trace()) / 2
    q_cw = torch.stack([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    assert torch.allclose(_quat_to_rotmat(q_cw), R, atol=1e-12)
    direct = render(*scene.gaussians, scene.camera, backend=backend)
    moved = _render_posed(scene, q_cw, V[:3, 3], backend)
    assert float(direct.alpha.max()) > 0.5
    for name in ("rgb", "depth", "alpha"):
        assert torch.allclose(getattr(direct, name), getattr(moved, name), atol=1e-10), name
    assert torch.equal(direct.radii, moved.radii)


def _pose_loss(scene, target, omega: torch.Tensor, tau: torch.Tensor, backend: str) -> torch.Tensor:  # noqa: ANN001
    out = _render_posed(scene, _axis_angle_to_quat(omega), tau, backend)
    return ((out.rgb - target.rgb) ** 2).sum() + 0.1 * ((out.depth - target.depth) ** 2).sum()


def test_pose_gradient_matches_finite_differences(make_scene) -> None:  # noqa: ANN001
    scene = _unposed(make_scene, seed=2)
    omega0 = torch.tensor([0.01, -0.02, 0.015], dtype=torch.float64)
    tau0 = torch.tensor([0.02, -0.01, 0.03], dtype=torch.float64)
    with torch.no_grad():
        target = _render_posed(scene, _axis_angle_to_quat(torch.tensor([1e-3, 0, 0], dtype=torch.float64)),
                               torch.zeros(3, dtype=torch.float64), "cpu")  # fmt: skip
    omega, tau = omega0.clone().requires_grad_(), tau0.clone().requires_grad_()
    g_omega, g_tau = torch.autograd.grad(_pose_loss(scene, target, omega, tau, "cpu"), [omega, tau])
    assert float(g_tau.abs().max()) > 1e-3

    def numeric(base: torch.Tensor, other: torch.Tensor, is_omega: bool) -> torch.Tensor:
        eps, out = 1e-6, torch.zeros(3, dtype=torch.float64)
        for k in range(3):
            step = torch.zeros(3, dtype=torch.float64)
            step[k] = eps
            with torch.no_grad():
                args_p = (base + step, other) if is_omega else (other, base + step)
                args_m = (base - step, other) if is_omega else (other, base - step)
                plus, minus = _pose_loss(scene, target, *args_p, "cpu"), _pose_loss(scene, target, *args_m, "cpu")
                out[k] = (plus - minus) / (2 * eps)
        return out

    assert torch.allclose(g_omega, numeric(omega0, tau0, True), rtol=1e-4, atol=1e-6)
    assert torch.allclose(g_tau, numeric(tau0, omega0, False), rtol=1e-4, atol=1e-6)


def test_pose_gradient_cpu_matches_torch(make_scene) -> None:  # noqa: ANN001
    scene = _unposed(make_scene, seed=3)
    with torch.no_grad():
        target = _render_posed(scene, _axis_angle_to_quat(torch.tensor([0, 2e-3, 0], dtype=torch.float64)),
                               torch.tensor([0.01, 0, 0], dtype=torch.float64), "torch")  # fmt: skip
    grads = {}
    for backend in ("cpu", "torch"):
        omega = torch.tensor([0.02, 0.01, -0.01], dtype=torch.float64, requires_grad=True)
        tau = torch.tensor([-0.01, 0.02, 0.0], dtype=torch.float64, requires_grad=True)
        grads[backend] = torch.autograd.grad(_pose_loss(scene, target, omega, tau, backend), [omega, tau])
    for a, b in zip(grads["cpu"], grads["torch"]):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-12)


def test_viewmat_requiring_grad_is_refused_by_cpu(make_scene) -> None:  # noqa: ANN001
    scene = _unposed(make_scene, seed=4)
    cam = scene.camera
    viewmat = torch.eye(4, dtype=torch.float64, requires_grad=True)
    camera = Camera(viewmat, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    with pytest.raises(ValueError, match="viewmat requires grad"):
        render(*scene.gaussians, camera, backend="cpu")
    # The torch reference differentiates it directly.
    out = render(*scene.gaussians, camera, backend="torch")
    (g,) = torch.autograd.grad(out.rgb.sum(), [viewmat])
    assert float(g.abs().max()) > 0
