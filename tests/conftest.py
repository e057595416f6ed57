"""Fixtures shared across test folders."""
import pytest


@pytest.fixture(scope="session")
def quick_dataset(tmp_path_factory):
    """The `needle synth --preset quick` dataset, exported once per test session."""
    from needle.drivers.sim.dataset_export import export_dataset, quick_preset

    root = tmp_path_factory.mktemp("quick_dataset")
    export_dataset(quick_preset(seed=0), root, seed=0, show_progress=False)
    return root
