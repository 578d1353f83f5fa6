"""The paper's Table I and Fig. 4 from a checkout: ``python examples/reproduce_paper.py [flags]``, as ``jneedle-reproduce``.

Everything lives in :mod:`jneedle.cli.reproduce` (flags: ``--help``); this file
only makes a checkout runnable before (or without) ``pip install``.
"""

import os
import sys

if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
    from jneedle.cli.reproduce import main

    sys.exit(main())
