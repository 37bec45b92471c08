"""``python -m cosim.ssp libcosim ...``: the child process of :func:`cosim.ssp.run_ssp_with_libcosim`."""

import sys

from cosim.ssp.libcosim import _main

sys.exit(_main())
