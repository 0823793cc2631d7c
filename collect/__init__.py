"""Device drivers, the simulated rig, teleoperation and the synchronized MCAP recorder (no torch here)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vtam-studio")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"
