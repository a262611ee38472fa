"""Clocks: the device-robot clock offset and the joint-state latency.

The offset search (rotation-speed correlation, then a refinement on motion
pairs), its offline use on a session, its online use in the daemon (a Kalman
filter fed by refinements), and ``slamcal import``, whose ``--time-offset
auto`` runs the search.

May import: ``core``, ``io``, ``estimator.config``, ``estimator.errors``.
Nothing above (solve, wire, sim).
"""
