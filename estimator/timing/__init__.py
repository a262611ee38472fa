"""Clocks: the device-robot clock offset and the joint-state latency.

Rotation tracks (``tracks``), the offset search on them (``search``:
rotation-speed correlation, then a refinement on motion pairs), its offline
use on a session (``offline``: the ``Timing`` calib.yaml keeps), its online
use in the daemon (``online``: a Kalman filter fed by refinements), and
``slamcal import`` (``importing``), whose ``--time-offset auto`` runs the search.

May import: ``core``, ``io``, ``estimator.config``, ``estimator.errors``.
Nothing above (solve, wire, sim).
"""
