"""The one error tree of Coko-SLAM. Library code raises these; only the CLI turns them into exit codes."""


class CokoError(Exception):
    """Base class of every error Coko-SLAM raises on purpose."""


class ConfigError(CokoError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""


class DatasetError(CokoError):
    """A dataset on disk is missing, unreadable or inconsistent."""


class BackendUnavailable(CokoError):
    """A requested compute backend (native module, gsplat, CUDA) cannot be used on this machine."""


class TransportError(CokoError):
    """A message could not be encoded, decoded, validated or delivered."""
