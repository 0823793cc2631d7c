"""The `vtam` command line: one entry point whose subcommands drive collect/, dataset/, train/ and web/."""

from collect import __version__

__all__ = ["__version__"]
