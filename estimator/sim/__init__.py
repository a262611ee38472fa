"""Simulation and evaluation: sessions with ground truth, errors against it, the demo.

The simulator (``slamcal simulate``), the error metrics and ``slamcal
evaluate``, and ``slamcal demo``, which runs the whole system.

May import: every layer below. Nothing outside ``sim`` (but the CLI's
command table) imports it.
"""
