"""Zenoh: keys and sessions, the ROS 2 profiles (``wire.ros``), the daemon shell, replay / record / echo.

The daemon drives any ``core.interface.Estimator`` and knows no solver;
``wire.run`` (``slamcal run``) is the one module here that imports
``solve`` to build one by name.

May import: ``core``, ``io``, ``timing``, ``estimator.config``,
``estimator.errors``; ``solve`` from ``wire.run`` only. Not ``sim``.
"""
