"""Closed-loop ultrasound-guided robotic needle insertion.

Sub-packages (each a folder of the design card, mapped into this namespace):
  needle.perception  MambaXCTrack model, streaming tracker, datasets, training, evaluation
  needle.control     estimator, MPC, trajectory generation, supervisor and safety
  needle.drivers     CANopen stage drives, ultrasound sources, OpenIGTLink, mocks, simulated world
  needle.scenarios   scenario files, the closed-loop runner, metrics and reports
Shared here: errors, configuration loading, events, frames/geometry, the CLI.
"""
__version__ = "0.1.0"
