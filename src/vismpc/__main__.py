"""`python -m vismpc` is the `vismpc` command."""

from vismpc.cli import main

main()
