"""Zenoh: keys and sessions, the ROS 2 profiles (``wire.ros``), the daemon shell, replay / record / echo, the dashboard.

``slamcal dashboard`` is ``wire.dashboard`` (the web server and the CLI;
aiohttp) over ``wire.fleet`` (what it hears of each robot), with its page in
``dashboard_page/`` (package data: HTML, JavaScript, CSS).

The daemon drives any ``core.interface.Estimator`` and knows no solver;
``wire.run`` (``slamcal run``) imports ``solve`` to build one by name, and
``wire.capture`` (``slamcal capture``) to guide a recording; no other
module here imports ``solve``.

May import: ``core``, ``io``, ``timing``, ``estimator.config``,
``estimator.errors``; ``solve`` from ``wire.run`` and ``wire.capture`` only. Not ``sim``.
"""
