"""MAGiC-SLAM's bytes for our submaps, counted the way its release code makes them (issue 14, item 1).

MAGiC-SLAM's agent ships each finished submap as the dict `Agent.get_submap_data` builds, written by
`io_utils.save_dict_to_ckpt` = `torch.save(dict, path, _use_new_zipfile_serialization=False)` (legacy
format, pickle protocol 2); its "data transmitted" is the size of these files
(../shared/reference-code-facts.md §8). For every submap one of our agents sent, this module builds
the same dict locally from the same content (our Gaussians, keyframes, frame range, poses and the
dataset's anchor frame), serialises it with that call into an `io.BytesIO` and keeps only `len()`.
Nothing of it is sent, stored or loaded: our wire stays pickle-free (`transport.wire`), and this
dict never leaves the function that measures it.

The dict, key by key as the release code fills it (shapes for a submap of N Gaussians):

- agent_id, submap_id: int. submap_start_frame_id, submap_end_frame_id: int (end inclusive).
- gaussian_model_params (`GaussianModel.capture_dict`, CPU float32 torch tensors):
  xyz [N,3], features_dc [N,1,3] (SH DC), features_rest [N,0,3] (SH degree 0: empty, as MAGiC
  stores it), scaling [N,3] log-scales, rotation [N,4] raw wxyz, opacity [N,1] logit: our values;
  max_radii2D [N], xyz_gradient_accum [N,1], denom [N,1]: zeros (what `training_setup` leaves);
  keyframe_id_to_gaussian_id {0: int64 [B]}: `add_points` always writes key 0, so only the last
  seeded batch is kept; we do not record that batch, so B = round(N / K) (our mean Gaussians per
  keyframe, K keyframes); active_sh_degree 0, spatial_lr_scale 6;
  optimizer: a real `torch.optim.Adam(...).state_dict()` over the six named groups with MAGiC's
  learning rates. `training_setup` makes a fresh Adam on every frame before `start_new_submap`, so
  a submap closed by a new one carries no moments (param_groups only). The last submap is sent
  as the model stands after the agent's last frame: when that frame was a keyframe (mapped), it
  carries step + exp_avg + exp_avg_sq of all six groups (f_dc and f_rest too: the opacity pruning
  at iteration // 2, which always runs, re-enables their gradients), i.e. 112 B per Gaussian. We
  apply this to an agent's last submap iff the agent's last frame is among its keyframe ids.
  The moments' values are zeros (one Adam step on zero gradients): raw tensor storages are written
  byte for byte, so their size does not depend on their values.
- submap_c2ws, submap_gt_c2ws: float32 numpy [F,4,4], our agent's estimated pose of every frame
  of the submap (agent_<id>/trajectory.tum) and the dataset's ground truth. A submap spans the
  frames from its anchor (first keyframe) to the frame before the next submap's anchor; the last
  submap stops one frame before the agent's last frame, as the copy MAGiC's agent sends does
  (`get_submap_data(frame_id)` with the loop's last frame_id: slice [start, frame_id)).
- keyframe_ids: int64 numpy [K]. submap_features: float32 numpy [1,384], the first keyframe's
  descriptor (ours when it has 384 dimensions, else zeros).
- point_cloud: float64 numpy [M,6], xyz in the anchor camera frame + rgb in [0,1] of every valid
  pixel (0 < depth <= 100 m, Open3D's `create_from_rgbd_image(depth_trunc=100,
  project_valid_depth_only=True)`) of the anchor frame at the run's resolution, from the dataset.

MAGiC's release code has one mode (the point cloud is always in the dict), so a cell's
MAGiC-equivalent counts the point cloud whatever our own transmission mode was.

Why the real serialisation and not a formula: tensors are stored raw (4 B per float32), but numpy
arrays go through pickle protocol 2, which writes their bytes as a latin-1 string in UTF-8: every
byte >= 0x80 takes two. The float64 point cloud, half of whose mantissa bytes are >= 0x80, costs
about 72 B per point, not 48. `field_bytes` is that per-field arithmetic; it explains the
serialised length to within the pickle's own bookkeeping (a few hundred bytes), see the tests.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cokoslam.datasets import MultiAgentDataset
from cokoslam.geometry.projection import backproject_valid
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

log = logging.getLogger(__name__)

DESCRIPTOR_DIM = 384  # MAGiC's DINOv2 ViT-S/14 descriptor
DEPTH_TRUNC_M = 100.0  # rgbd2ptcloud's depth_trunc
SPATIAL_LR_SCALE = 6
# GaussianModel.training_setup with arguments.py's OptimizationParams (reference-code-facts.md §1.4).
ADAM_GROUPS = (("xyz", 0.00016 * SPATIAL_LR_SCALE), ("f_dc", 0.0025), ("f_rest", 0.0025 / 20.0), ("opacity", 0.05),
               ("scaling", 0.001 * SPATIAL_LR_SCALE), ("rotation", 0.001))
GROUPS = {  # field -> group, for the per-field breakdown
    "xyz": "gaussians", "features_dc": "gaussians", "features_rest": "gaussians", "scaling": "gaussians",
    "rotation": "gaussians", "opacity": "gaussians",
    "max_radii2D": "training_state", "xyz_gradient_accum": "training_state", "denom": "training_state",
    "keyframe_id_to_gaussian_id": "training_state",
    "optimizer": "optimizer",
    "submap_c2ws": "poses", "submap_gt_c2ws": "poses",
    "point_cloud": "point_cloud",
}
FIELD_GROUPS = ("gaussians", "training_state", "optimizer", "poses", "point_cloud", "other")


# ----------------------------------------------------------------------------------------------
# the dict and its size
# ----------------------------------------------------------------------------------------------
def anchor_point_cloud(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """[M, 6] float64: `ptcloud2numpy(rgbd2ptcloud(rgb, depth, K, I))` of MAGiC-SLAM, xyz in the
    camera frame and rgb / 255, for every pixel with 0 < depth <= 100 m (row-major order).
    depth: [H, W] metres; rgb: [H, W, 3] uint8."""
    d = np.asarray(depth, dtype=np.float32)
    keep = np.isfinite(d) & (d > 0) & (d <= DEPTH_TRUNC_M)
    v, u = np.nonzero(keep)
    xyz = backproject_valid(d, intr.K, keep)
    return np.concatenate([xyz, np.asarray(rgb)[v, u].astype(np.float64) / 255.0], 1)


def _optimizer_state(params: dict[str, torch.Tensor], with_moments: bool) -> dict:
    """A real Adam state_dict over MAGiC's six named groups; with moments after one step."""
    tensors = {name: torch.nn.Parameter(params[name].clone()) for name, _ in ADAM_GROUPS}
    opt = torch.optim.Adam([{"params": [tensors[name]], "lr": lr, "name": name} for name, lr in ADAM_GROUPS], lr=0.0, eps=1e-15)
    if with_moments:
        for p in tensors.values():
            p.grad = torch.zeros_like(p)
        opt.step()
    return opt.state_dict()


def magic_submap_dict(
    msg: SubmapMessage, start: int, end: int, c2ws: np.ndarray, gt_c2ws: np.ndarray, point_cloud: np.ndarray, *,
    with_moments: bool,
) -> dict:
    """MAGiC-SLAM's `get_submap_data` dict for the content of `msg` (see the module docstring).

    start, end: the submap's first and last frame (inclusive, MAGiC's submap_end_frame_id);
    c2ws, gt_c2ws: [F, 4, 4] estimated and ground-truth poses of its frames (F = end - start + 1);
    point_cloud: [M, 6] float64 (`anchor_point_cloud`); with_moments: the optimizer carries Adam
    moments (the last submap when the agent's last frame was a keyframe)."""
    g = msg.gaussians
    n = msg.n_gaussians
    t = lambda a: torch.from_numpy(np.array(a, dtype=np.float32))  # noqa: E731 (a copy: every field its own storage)
    params = {
        "xyz": t(g["means"]).reshape(n, 3),
        "f_dc": t(g["f_dc"]).reshape(n, 1, 3),
        "f_rest": torch.zeros((n, 0, 3), dtype=torch.float32),
        "opacity": t(g["opacity_logits"]).reshape(n, 1),
        "scaling": t(g["log_scales"]).reshape(n, 3),
        "rotation": t(g["quats"]).reshape(n, 4),
    }
    k = len(msg.keyframe_ids)
    batch = min(n, int(round(n / k))) if k else n
    features = np.asarray(msg.keyframe_features, dtype=np.float32)
    descriptor = features[:1].copy() if features.ndim == 2 and features.shape[1] == DESCRIPTOR_DIM and len(features) \
        else np.zeros((1, DESCRIPTOR_DIM), np.float32)
    model = {
        "active_sh_degree": 0,
        "xyz": params["xyz"],
        "features_dc": params["f_dc"],
        "features_rest": params["f_rest"],
        "scaling": params["scaling"],
        "rotation": params["rotation"],
        "opacity": params["opacity"],
        "max_radii2D": torch.zeros(n),
        "xyz_gradient_accum": torch.zeros((n, 1)),
        "denom": torch.zeros((n, 1)),
        "spatial_lr_scale": SPATIAL_LR_SCALE,
        "optimizer": _optimizer_state(params, with_moments),
        "keyframe_id_to_gaussian_id": {0: torch.arange(n - batch, n)},
    }
    return {
        "agent_id": int(msg.agent_id),
        "submap_id": int(msg.submap_id),
        "gaussian_model_params": model,
        "submap_start_frame_id": int(start),
        "submap_end_frame_id": int(end),
        "submap_c2ws": np.asarray(c2ws, dtype=np.float32).reshape(-1, 4, 4),
        "submap_gt_c2ws": np.asarray(gt_c2ws, dtype=np.float32).reshape(-1, 4, 4),
        "keyframe_ids": np.array([int(i) for i in msg.keyframe_ids], dtype=np.int64),
        "submap_features": descriptor,
        "point_cloud": np.ascontiguousarray(point_cloud, dtype=np.float64),
    }


def serialised_size(obj: Any) -> int:
    """len() of `torch.save(obj, _use_new_zipfile_serialization=False)`, the way MAGiC-SLAM writes
    its submaps (pickle protocol 2). The bytes are made in memory and dropped; never loaded."""
    buf = io.BytesIO()
    torch.save(obj, buf, _use_new_zipfile_serialization=False)
    return len(buf.getbuffer())


def data_bytes(obj: Any) -> int:
    """The per-field byte arithmetic of a legacy torch.save: a tensor's storage raw; a numpy
    array's bytes, plus one for every byte >= 0x80 (protocol 2 writes them as a latin-1 string in
    UTF-8); containers summed; scalars and pickle bookkeeping not counted."""
    if isinstance(obj, torch.Tensor):
        return obj.untyped_storage().nbytes()
    if isinstance(obj, np.ndarray):
        raw = np.frombuffer(np.ascontiguousarray(obj).tobytes(), np.uint8)
        return int(raw.size + np.count_nonzero(raw >= 0x80))
    if isinstance(obj, dict):
        return sum(data_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(data_bytes(v) for v in obj)
    return 0


def field_bytes(submap: dict) -> dict[str, int]:
    """`data_bytes` of a `magic_submap_dict`, by group (FIELD_GROUPS)."""
    out = dict.fromkeys(FIELD_GROUPS, 0)
    fields = {**{k: v for k, v in submap.items() if k != "gaussian_model_params"}, **submap["gaussian_model_params"]}
    for key, value in fields.items():
        out[GROUPS.get(key, "other")] += data_bytes(value)
    return out


# ----------------------------------------------------------------------------------------------
# a run
# ----------------------------------------------------------------------------------------------
def _agent_poses(run_dir: Path, agent: int, seq, notes: list[str]) -> tuple[int, dict[int, np.ndarray]]:
    """(frames the agent processed, {dataset frame: estimated T_wc}) from agent_<id>/trajectory.tum."""
    from cokoslam.evaluation.run_eval import frame_indices, read_tum  # lazy: run_eval imports this module

    path = run_dir / f"agent_{agent}" / "trajectory.tum"
    if not path.is_file():
        notes.append(f"agent {agent}: no trajectory.tum: all {len(seq)} frames assumed, estimated poses = identity")
        return len(seq), {}
    ts, poses = read_tum(path)
    idx = frame_indices(ts, seq)
    tracked = {int(i): T for i, T in zip(idx, poses) if i >= 0}
    return (max(tracked) + 1 if tracked else len(seq)), tracked


def agent_magic_bytes(run_dir: Path, agent: int, seq, messages: list[SubmapMessage], notes: list[str]) -> dict:
    """Per submap of one agent: our stored wire bytes and the MAGiC-equivalent torch.save length."""
    n_frames, tracked = _agent_poses(run_dir, agent, seq, notes)
    eye = np.eye(4)
    gt = np.asarray(seq.gt_poses) if seq.gt_poses is not None else None
    if gt is None:
        notes.append(f"agent {agent}: no ground-truth poses: submap_gt_c2ws = identity")
    order = sorted(messages, key=lambda m: m.submap_id)
    anchors = [int(m.keyframe_ids[0]) for m in order]
    rows = []
    for i, msg in enumerate(order):
        start = anchors[i]
        stop = anchors[i + 1] if i + 1 < len(order) else max(start, n_frames - 1)  # exclusive, see the docstring
        frames = range(start, stop)
        c2ws = np.stack([tracked.get(f, eye) for f in frames]) if len(frames) else np.zeros((0, 4, 4))
        gts = np.stack([gt[f] if gt is not None and f < len(gt) else eye for f in frames]) if len(frames) else np.zeros((0, 4, 4))
        frame = seq[start]
        cloud = anchor_point_cloud(frame.depth, frame.rgb, seq.intrinsics)
        last = i + 1 == len(order)
        moments = last and (n_frames - 1) in {int(k) for k in msg.keyframe_ids}
        submap = magic_submap_dict(msg, start, stop - 1, c2ws, gts, cloud, with_moments=moments)
        size = serialised_size(submap)
        parts = field_bytes(submap)
        del submap
        stored = run_dir / "store" / f"agent_{agent}" / f"submap_{msg.submap_id}.coko"
        rows.append({
            "submap": int(msg.submap_id), "frames": [start, stop - 1], "keyframes": len(msg.keyframe_ids),
            "gaussians": msg.n_gaussians, "point_cloud_points": int(len(cloud)), "adam_moments": bool(moments),
            "ours": stored.stat().st_size if stored.is_file() else None, "magic": size,
            "fields": parts, "pickle_overhead": size - sum(parts.values()),
            "dominant": max(parts, key=parts.get),
        })
    ours = [r["ours"] for r in rows]
    return {
        "bytes": sum(r["magic"] for r in rows),
        "ours_submap_bytes": sum(ours) if all(o is not None for o in ours) else None,
        "frames": n_frames,
        "submaps": rows,
    }


def magic_equivalent(run_dir: Path, ds: MultiAgentDataset, messages: dict[int, list[SubmapMessage]]) -> dict:
    """metrics["bytes"]["magic_equivalent"]: every agent's submaps (`messages`, as the server
    stored them) counted as MAGiC-SLAM's release code would send them (module docstring)."""
    notes: list[str] = []
    agents = {}
    for a in sorted(messages):
        if not messages[a]:
            continue
        if a not in ds.agents:
            notes.append(f"agent {a}: not in the dataset, not counted")
            continue
        agents[str(a)] = agent_magic_bytes(Path(run_dir), a, ds.agents[a], messages[a], notes)
    return {
        "method": "len(torch.save(MAGiC-SLAM's get_submap_data dict of our content, _use_new_zipfile_serialization=False)); "
                  "measured in memory, never sent or stored",
        "torch": torch.__version__,
        "total": sum(v["bytes"] for v in agents.values()),
        "agents": agents,
        "notes": notes,
    }


def magic_equivalent_of_run(run_dir: Path, dataset_path: Path | None = None) -> dict:
    """`magic_equivalent` of a finished run folder on its own: the run's config, dataset (at the
    run's resize and stride) and the server's store."""
    from cokoslam.config.loader import load_config
    from cokoslam.evaluation.run_eval import RunFolderError, _load_run_dataset, read_store, read_server_json, run_agent_ids

    run_dir = Path(run_dir)
    config = run_dir / "config.yaml"
    if not config.is_file():
        raise RunFolderError(f"{config}: missing (is this a finished run folder?)")
    cfg = load_config(config)
    ds = _load_run_dataset(cfg, dataset_path, run_dir)
    server = read_server_json(run_dir) if (run_dir / "server.json").is_file() else {}
    return magic_equivalent(run_dir, ds, {a: read_store(run_dir, a) for a in run_agent_ids(run_dir, server)})


def format_submaps(entry: dict) -> str:
    """A markdown table of `magic_equivalent`'s submaps (report.magic_submap_rows), an 'all' row per agent."""
    from cokoslam.evaluation.report import _markdown, magic_submap_rows

    headers, rows = magic_submap_rows({"bytes": {"magic_equivalent": entry}})
    out = []
    for key in sorted(entry.get("agents", {}), key=int):
        v = entry["agents"][key]
        out += [r for r in rows if r[0] == key]
        ours = v.get("ours_submap_bytes")
        ratio = "-" if ours is None or not v["bytes"] else f"{ours / v['bytes']:.1%}"
        n = sum(r["gaussians"] for r in v["submaps"])
        out.append([key, "all", "", "", f"{n:,}", "", "", "-" if ours is None else f"{ours / 1e6:.2f}", f"{v['bytes'] / 1e6:.2f}",
                    ratio, "", ""])
    return _markdown(headers, out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """`python -m cokoslam.evaluation.magic_bytes RUN [--dataset PATH]`: the per-submap table."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--dataset", type=Path, default=None)
    args = parser.parse_args(argv)
    entry = magic_equivalent_of_run(args.run, args.dataset)
    print(format_submaps(entry), end="")
    for note in entry["notes"]:
        print(f"note: {note}")
    total = sum(v["ours_submap_bytes"] or 0 for v in entry["agents"].values())
    print(f"\nall agents: ours {total / 1e6:.2f} MB of submaps, MAGiC code {entry['total'] / 1e6:.2f} MB "
          f"({total / entry['total']:.1%}); torch {entry['torch']}" if entry["total"] else "no submaps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
