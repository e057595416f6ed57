"""Fixtures shared across test folders."""
import pytest


@pytest.fixture(scope="session")
def quick_dataset(tmp_path_factory):
    """The `needle synth --preset quick` dataset, exported once per test session."""
    from needle.drivers.sim.dataset_export import export_dataset, quick_preset

    root = tmp_path_factory.mktemp("quick_dataset")
    export_dataset(quick_preset(seed=0), root, seed=0, show_progress=False)
    return root


_multicast_ports = iter(range(20))


@pytest.fixture(scope="session")
def multicast_available() -> bool:
    """Whether the project's udp_multicast bus (loopback multicast in python-can's wire format,
    drivers/can/loopback_bus.py) opens here: msgpack installed, multicast on the loopback interface."""
    from needle.drivers.can import BusConfig

    try:
        bus = BusConfig(interface="udp_multicast", channel="239.74.163.9", port=43999).open()
    except Exception:
        return False
    bus.shutdown()
    return True


@pytest.fixture
def multicast_bus(multicast_available):
    """A udp_multicast BusConfig no other test or test process shares: on Linux the port separates
    buses, the multicast group alone does not. Skips where udp_multicast is unavailable."""
    import os

    from needle.drivers.can import BusConfig

    if not multicast_available:
        pytest.skip("udp_multicast (loopback multicast) unavailable here")
    return BusConfig(interface="udp_multicast", channel="239.74.163.9",
                     port=44000 + (os.getpid() % 500) * 20 + next(_multicast_ports) % 20)
