"""The parts of the rosbag kind, by job; `cokoslam.datasets.rosbag` is the loader and re-exports them."""
