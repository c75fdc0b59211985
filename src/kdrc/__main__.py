"""``python -m kdrc``: the command line."""

from kdrc.cli.app import main

main()
