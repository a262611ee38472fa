"""Zenoh: keys and sessions, the daemon shell, replay / record / echo.

The daemon drives any ``core.interface.Estimator`` and knows no solver;
``wire.run`` (``slamcal run``) imports ``solve`` to build one by name, and
``wire.capture`` (``slamcal capture``) to guide a recording; no other
module here imports ``solve``.

May import: ``core``, ``io``, ``timing``, ``estimator.config``,
``estimator.errors``; ``solve`` from ``wire.run`` and ``wire.capture`` only. Not ``sim``.
"""
