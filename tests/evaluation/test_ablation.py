"""The ablation grid's cells, their overrides, and the tables re-made from saved cell results."""

import json

import pytest

from cokoslam.config import load_config
from cokoslam.config.presets import PRESETS, preset_overrides
from cokoslam.errors import ConfigError
from cokoslam.evaluation.ablation import Cell, format_ablation, grid, magic_baseline_mb
from cokoslam.launch import run_ablation


def test_grid_is_the_papers_twelve_cells_and_their_configs_resolve():
    cells = grid()
    assert len(cells) == 12 and len({c.name for c in cells}) == 12
    for cell in cells:
        cfg = load_config("synthetic", cell.overrides())
        assert cfg.agent.transmission == cell.mode
        assert cfg.compaction.enabled == cell.compaction
        assert cfg.keyframing.mode == ("feature" if cell.keyframing else "every_n")
        if not cell.keyframing:
            assert (cfg.keyframing.every_n, cfg.keyframing.new_submap_every) == (5, 50)
    with pytest.raises(ValueError, match="unknown transmission mode"):
        grid(("rd", "mesh"))


def _metrics(bytes_sent: dict, keyframes: dict, merged: list, psnr: float, rpe: dict | None = None, magic: dict | None = None,
             held_out: float | None = None) -> dict:
    m = {"agents": {a: {"bytes_sent": b, "keyframes": keyframes[a], "gaussians_sent": b // 56,
                        "bytes_by_kind": {"submap": b - 100_000, "heartbeat": 100_000}} for a, b in bytes_sent.items()},
         "merge": {"merged_agents": merged, "relative_pose_error": rpe or {}}, "render": {"train": {"psnr": psnr},
                                                                             "held_out": None if held_out is None else {"psnr": held_out}}}
    if magic is not None:  # evaluation.magic_bytes' entry, the parts the table reads
        m["bytes"] = {"magic_equivalent": {"total": sum(magic.values()), "agents": {a: {"bytes": b} for a, b in magic.items()}}}
    return m


def test_tables_are_remade_from_saved_cells_without_running(tmp_path):
    saved = {
        Cell("pcd", False, False): _metrics({"0": 4_000_000, "1": 6_000_000}, {"0": 30, "1": 30}, [0, 1], 34.0,
                                            {"1": {"trans_cm": 1.25, "rot_deg": 0.5}}, magic={"0": 20_000_000, "1": 30_000_000}),
        Cell("cd", True, True): _metrics({"0": 200_000, "1": 200_000}, {"0": 20, "1": 15}, [0, 1], 23.0,
                                         {"1": {"trans_cm": 610.0, "rot_deg": 179.0}}),
        Cell("rd", True, True): _metrics({"0": 300_000, "1": 200_000}, {"0": 20, "1": 15}, [0], 31.5,
                                         magic={"0": 6_000_000, "1": 4_000_000}, held_out=29.25),
    }
    for cell, m in saved.items():
        (tmp_path / cell.name).mkdir()
        (tmp_path / cell.name / "metrics.json").write_text(json.dumps(m))
    records = run_ablation("synthetic", [], tmp_path, report_only=True, progress=False)
    assert [(r["mode"], r["keyframing"], r["compaction"]) for r in records] == [
        ("pcd", False, False), ("rd", True, True), ("cd", True, True)]  # grid order
    pcd, rd, cd = records
    assert rd["bytes_per_agent"] == {"0": 300_000, "1": 200_000} and rd["keyframes_per_agent"] == {"0": 20, "1": 15}
    assert rd["merged"] is False and pcd["merged"] is True and rd["psnr"] == 31.5
    assert rd["psnr_held_out"] == 29.25 and pcd["psnr_held_out"] is None
    assert json.loads((tmp_path / "ablation.json").read_text()) == records
    table = (tmp_path / "ablation.md").read_text()
    # MAGiC's code: the cell's own content as MAGiC-SLAM sends it, then MB total over pcd -K -C's (50 MB).
    assert "| rd | on | on | 0.30 | 0.20 | 0.50 | 5.0% | 0.30 | 3.1% | 10.00 | 1.0% | 20 | 15 | 31.50 | 29.25 | no |" in table
    assert "| pcd | off (every 5th) | off | 4.00 | 6.00 | 10.00 | 100.0% | 9.80 | 100.0% | 50.00 | 20.0% |" in table
    assert "| cd | on | on | 0.20 | 0.20 | 0.40 | 4.0% | 0.20 | 2.0% | - | 0.8% |" in table  # no entry, no run folder
    assert pcd["magic_bytes_per_agent"] == {"0": 20_000_000, "1": 30_000_000} and cd["magic_bytes_per_agent"] is None
    assert "MB as MAGiC's code" in table and "vs MAGiC's code -K -C" in table
    assert pcd["rpe_max"] == {"trans_cm": 1.25, "rot_deg": 0.5} and rd["rpe_max"] is None
    assert table.count("| yes (1.2 cm, 0.5°) |") == 1 and "| wrongly (610.0 cm, 179.0°) |" in table
    assert format_ablation([]).startswith("# Ablation")
    assert magic_baseline_mb(records) == 50.0 and magic_baseline_mb([rd, cd]) is None
    png = (tmp_path / "ablation.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_magic_preset_is_the_magic_slam_configuration():
    cfg = load_config("synthetic", preset_overrides("magic"))
    assert cfg.keyframing.mode == "every_n" and cfg.keyframing.every_n == 5 and cfg.keyframing.new_submap_every == 50
    assert cfg.agent.transmission == "pcd" and not cfg.compaction.enabled
    assert cfg.server.loop_rule == "nearest" and cfg.server.loop_nearest_min_cos == 0.825
    assert cfg.registration.method == "icp_from_odometry" and cfg.pose_graph.robust_kernel == "none"
    assert preset_overrides(None) == [] and "magic" in PRESETS
    with pytest.raises(ConfigError, match="unknown preset 'magik'"):
        preset_overrides("magik")


def test_cells_are_selected_by_name_in_the_given_order():
    from cokoslam.evaluation.ablation import select_cells

    picked = select_cells(grid(), ["rd-K-C", "pcd-noK-noC"])
    assert [c.name for c in picked] == ["rd-K-C", "pcd-noK-noC"]
    assert select_cells(grid(), None) == grid()
    with pytest.raises(ValueError, match="unknown ablation cell"):
        select_cells(grid(), ["rd-K"])


def test_ablation_over_scenes_reports_mean_and_spread_per_cell(tmp_path):
    from cokoslam.launch import run_ablation_over_scenes

    # Two scenes (seeds), the MAGiC-like cell and the default in each; the default merges in one only.
    saved = {
        "seed0": {Cell("pcd", False, False): _metrics({"0": 4_000_000, "1": 6_000_000}, {"0": 30, "1": 30}, [0, 1], 34.0,
                                                      magic={"0": 20_000_000, "1": 30_000_000}),
                  Cell("rd", True, True): _metrics({"0": 300_000, "1": 200_000}, {"0": 20, "1": 15}, [0, 1], 32.0,
                                                   {"1": {"trans_cm": 3.0, "rot_deg": 0.4}}, held_out=27.0)},
        "seed1": {Cell("pcd", False, False): _metrics({"0": 2_000_000, "1": 3_000_000}, {"0": 30, "1": 30}, [0, 1], 33.0,
                                                      magic={"0": 10_000_000, "1": 15_000_000}),
                  Cell("rd", True, True): _metrics({"0": 400_000, "1": 100_000}, {"0": 25, "1": 10}, [0], 30.0, held_out=25.0)},
    }
    for scene, cells in saved.items():
        for cell, m in cells.items():
            (tmp_path / scene / cell.name).mkdir(parents=True)
            (tmp_path / scene / cell.name / "metrics.json").write_text(json.dumps(m))
    scenes = [(name, tmp_path / "unused", None) for name in saved]
    summary = run_ablation_over_scenes("synthetic", [], tmp_path, scenes, report_only=True, progress=False)
    assert [s["run"] for s in summary] == ["pcd-noK-noC", "rd-K-C"]  # grid order
    rd = summary[1]
    assert rd["scenes"] == ["seed0", "seed1"] and rd["merged"] == 1
    # Per scene 0.5 / 10 MB = 5 % and 0.5 / 5 MB = 10 %: mean 7.5 %, sample std 3.54 %.
    assert rd["vs_pcd"]["mean"] == pytest.approx(0.075) and rd["vs_pcd"]["std"] == pytest.approx(0.0353553, rel=1e-5)
    assert rd["vs_magic"]["mean"] == pytest.approx((0.5 / 50 + 0.5 / 25) / 2)
    assert rd["psnr"] == {"mean": 31.0, "std": pytest.approx(2**0.5), "n": 2}
    assert rd["rpe_max_cm"] == {"mean": 3.0, "std": 0.0, "n": 1}  # over the merged scene only
    table = (tmp_path / "ablation_seeds.md").read_text()
    assert "| rd | on | on | 2 | 0.50 ± 0.00 | 7.5 ± 3.5 % | 1.5 ± 0.7 % | 35.0 ± 0.0 | 31.00 ± 1.41 | 26.00 ± 1.41 | 1 of 2 | 3.00 ± 0.00 (1) |" in table
    assert (tmp_path / "seed0" / "ablation.md").is_file() and json.loads((tmp_path / "ablation_seeds.json").read_text())["scenes"] == ["seed0", "seed1"]
    with pytest.raises(ValueError, match="share a folder name"):
        run_ablation_over_scenes("synthetic", [], tmp_path, [("a", tmp_path, None), ("a", tmp_path, 1)], report_only=True, progress=False)


def test_ablation_scenes_come_from_folders_or_seeds_never_both(tmp_path):
    from cokoslam.launch import ablation_scenes, demo_scene_path

    a, b = tmp_path / "room_a", tmp_path / "room_b"
    assert ablation_scenes([a, b], None, 2, 300) == [("room_a", a, None), ("room_b", b, None)]
    assert ablation_scenes([], "0, 2", 2, 300, make=False) == [("seed0", demo_scene_path(2, 300, 0), 0),
                                                               ("seed2", demo_scene_path(2, 300, 2), 2)]
    for datasets, seeds in (([a], "1"), ([], None)):
        with pytest.raises(ValueError, match="not both and not neither"):
            ablation_scenes(datasets, seeds, 2, 300, make=False)
    with pytest.raises(ValueError, match="comma-separated list of integers"):
        ablation_scenes([], "0,x", 2, 300, make=False)
