"""Mock CANopen CiA 402 drives (canopen LocalNode + the shipped EDS) backed by simulated axes."""
from needle.drivers.mock.drive import MockDrive
from needle.drivers.mock.faults import MockFault
from needle.drivers.mock.rig import MockRig

__all__ = ["MockDrive", "MockFault", "MockRig"]
