"""Offline evaluation: trajectory and rendering metrics. Reads ground truth; the live path never does."""
