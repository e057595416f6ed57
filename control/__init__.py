"""Estimator, MPC, trajectory generation, supervisor and safety. Knows nothing of CAN or images."""
