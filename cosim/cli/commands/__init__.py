"""One module per ``eps-cosim`` subcommand (see :mod:`cosim.cli.main`)."""
