"""The ``eps-cosim`` command: parsers, one module per subcommand, the generated reference pages."""
