"""Params dataclasses take their defaults from the config schema, and factories fill them by key name."""

import dataclasses

import pytest
from pydantic import BaseModel

from cokoslam.agent.agent import compaction_params, mapper_params, tracker_params
from cokoslam.agent.mapper import CompactionParams, MapperParams
from cokoslam.agent.tracker import TrackerParams
from cokoslam.config import CokoConfig, load_config
from cokoslam.config.params import from_section, schema_defaults
from cokoslam.server.pipeline import LoopParams, PoseGraphParams, server_params
from cokoslam.server.registration import RegistrationParams

SECTIONS = {TrackerParams: "tracking", MapperParams: "mapping", CompactionParams: "compaction", LoopParams: "server",
            PoseGraphParams: "pose_graph", RegistrationParams: "registration"}


@pytest.mark.parametrize("cls", list(SECTIONS), ids=lambda c: c.__name__)
def test_params_fields_named_like_config_keys_default_to_the_schema(cls):
    section = getattr(CokoConfig(), SECTIONS[cls])
    keys = type(section).model_fields
    shared = [f for f in dataclasses.fields(cls) if f.name in keys]
    assert shared, cls
    for f in shared:
        assert f.default == getattr(section, f.name), f"{cls.__name__}.{f.name}"


def test_a_params_default_of_its_own_for_a_config_key_is_refused():
    class Section(BaseModel):
        x: int = 1

    with pytest.raises(TypeError, match="config/schema.py"):
        @dataclasses.dataclass
        @schema_defaults(Section)
        class Bad:
            x: int = 2


def test_factories_carry_every_shared_key_from_the_config():
    cfg = load_config(None, ["tracking.gn_iterations=7", "mapping.ssim_weight=0.3", "compaction.phase=both",
                             "server.loop_rank=margin", "pose_graph.kernel_scale=2.5", "registration.rd_views=3",
                             "registration.color_check=false", "registration.voxel_size=0.04", "merge.carve_margin=0.0"])
    assert tracker_params(cfg).gn_iterations == 7
    assert mapper_params(cfg).ssim_weight == 0.3
    assert compaction_params(cfg).phase == "both"
    p = server_params(cfg)
    assert p.loop.loop_rank == "margin" and p.pose_graph.kernel_scale == 2.5
    assert p.rd_views == 3 and p.color_check is False and p.carve_margin_m == 0.0
    assert p.registration.voxel_size == pytest.approx(0.04)
    assert compaction_params(load_config(None, ["compaction.enabled=false"])) is None
    assert from_section(PoseGraphParams, cfg.pose_graph, max_iterations=5).max_iterations == 5
