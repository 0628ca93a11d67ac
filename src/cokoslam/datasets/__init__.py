"""RGB-D datasets: one contract (`base.RGBDDataset`), a plain registry (`DATASETS`), one module per layout.

    ds = load_dataset("auto", "data/Office-0", resize=(600, 340), stride=2)
    frame = ds.agents[0][0]                # RGBDFrame, read from disk on access
    print(describe(ds))

`MultiAgentDataset.gt_world_from_agent` and every `gt_poses` are ground truth for evaluation only.
"""

from .base import FileRGBDSequence, HeldOutViews, LoadOptions, MultiAgentDataset, RGBDDataset
from .registry import DATASETS, detect_kind, known_kinds, load_dataset
from .summary import describe

__all__ = [
    "DATASETS",
    "FileRGBDSequence",
    "HeldOutViews",
    "LoadOptions",
    "MultiAgentDataset",
    "RGBDDataset",
    "describe",
    "detect_kind",
    "known_kinds",
    "load_dataset",
]
