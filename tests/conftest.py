"""Test-wide settings. OpenMP waits passively (as the coko command does) so that the tests, which
share two cores with each other's subprocesses, are not slowed by spinning threads."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
