"""Synthetic multi-agent RGB-D datasets with exact ground truth (DESIGN.md §7).

A procedural, textured L-shaped room is ray-cast on the CPU with Open3D for several agents on
smooth, overlapping paths, and written in the ReplicaMultiagent layout (see generate.py), so
the ReplicaMultiagent loader reads it. Entry point: `generate_dataset`.
"""

from cokoslam.synth.generate import SynthSummary, generate_dataset, matches_manifest

__all__ = ["SynthSummary", "generate_dataset", "matches_manifest"]
