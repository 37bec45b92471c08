"""The ``eps-cosim`` program's first code: a Ctrl-C while the command line loads ends it as a later one does."""

import os
import sys


def entry():
    """The ``eps-cosim`` program: :func:`cosim.cli.main.entry`, with a Ctrl-C during its import said in one line."""
    try:
        from cosim.cli.main import entry as run
    except KeyboardInterrupt:
        print("eps-cosim: interrupted", file=sys.stderr)
        sys.stderr.flush()
        os._exit(130)
    run()
