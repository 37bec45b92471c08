#!/usr/bin/env python3
"""Build the four EPS FMUs and validate them with fmpy.

    python build_fmu.py [--out DIR]            (default DIR: dist/)
    python build_fmu.py --native [--out DIR]   (C source-code FMUs that need no Python)
    python build_fmu.py --native --platforms x86_64-linux,x86_64-windows   (the binaries to compile)
    python build_fmu.py --native --fmi 3       (the same as FMI 3.0 FMUs, default DIR: dist/native3/)

Same as ``eps-cosim build``.  Exits non-zero with a message on any problem.
"""

import sys

from cosim.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["build", *sys.argv[1:]]))
