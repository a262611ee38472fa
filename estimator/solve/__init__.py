"""The estimators and solvers: graphs from samples, estimates out.

Graph pieces shared by the daemon and smoothing, the pass-through and the
online (iSAM2) estimators that implement ``core.interface.Estimator``,
offline calibration (``slamcal calibrate``) and offline smoothing
(``slamcal smooth``), and both over several sessions in worker processes
(``solve.many``).

May import: ``core``, ``io``, ``timing``, ``factors``, ``estimator.config``,
``estimator.errors``, ``estimator.progress``. Nothing above (wire, sim).
"""
