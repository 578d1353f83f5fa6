"""Command-line programs, installed as console scripts (``pyproject.toml``) and run from a checkout.

* :mod:`jneedle.cli.tune`: ``jneedle-tune``, or ``python tuning/optimize_gains.py`` (the main job).
* :mod:`jneedle.cli.reproduce`: ``jneedle-reproduce``, or ``python examples/reproduce_paper.py``.
"""
