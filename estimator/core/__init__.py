"""The vocabulary: what every other layer speaks.

The estimator interface (the sample and estimate types and the ``Estimator``
protocol with its thread contract), stream events and rejection reasons,
rigid-transform and rotation math, ``Samples``, the robot's kinematics, the
``Calibration`` type, the one atomic file writer and the one plain-data
converter.

May import: ``estimator.errors``, ``estimator.config``, ``factors``, and
third-party libraries. Nothing above (io, timing, solve, wire, sim).
"""
