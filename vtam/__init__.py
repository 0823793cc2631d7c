"""The `vtam` command line: one entry point whose subcommands drive collect/, dataset/, train/ and web/."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vtam-studio")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
