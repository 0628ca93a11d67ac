"""Coko-SLAM: multi-agent RGB-D SLAM with compact 3D Gaussian submaps.

Importing the package is cheap: nothing heavy (torch, open3d, the native module) is imported here.
"""

__version__ = "0.1.0"
