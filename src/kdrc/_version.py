"""The package version (one place; ``kdrc.__version__`` and every result's metadata read it)."""

__version__ = "0.1.0"
