"""``python -m qpbench.cli``: the ``qpbench`` command (:func:`qpbench.cli.main`)."""

import sys

from qpbench.cli import main

sys.exit(main())
