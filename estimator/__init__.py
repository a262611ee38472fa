"""slamcal estimator: graphs, solvers and the I/O at their edge (sessions, Zenoh, config, CLI)."""
