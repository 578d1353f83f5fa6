"""The main job from a checkout: ``python tuning/optimize_gains.py [flags]``, the same program as ``jneedle-tune``.

Everything lives in :mod:`jneedle.cli.tune` (flags: ``--help``); this file only
makes a checkout runnable before (or without) ``pip install``.
"""

import os
import sys

if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
    from jneedle.cli.tune import main

    sys.exit(main())
