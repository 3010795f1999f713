"""`python -m vismpc` is the `vismpc` command."""

from vismpc.entry import main

main()
