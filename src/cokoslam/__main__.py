"""`python -m cokoslam` is the `coko` command."""

from cokoslam.cli.app import main

main()
