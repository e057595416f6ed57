"""OpenIGTLink outputs for the lab (3D Slicer) and a PLUS-like image server for dry runs."""
from needle.drivers.igtl.server import BoundIgtlServer, IgtlServerConfig, TipPublisher
from needle.drivers.igtl.plus_sim import PlusLikeServer

__all__ = ["BoundIgtlServer", "IgtlServerConfig", "PlusLikeServer", "TipPublisher"]
