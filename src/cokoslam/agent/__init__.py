"""The agent: tracking, keyframing, mapping, compaction and submap finalisation (DESIGN §4)."""
