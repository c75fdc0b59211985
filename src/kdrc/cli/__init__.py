"""The ``kdrc`` command line: each command parses, calls the library and prints."""

from kdrc.cli.app import app, main

__all__ = ["app", "main"]
