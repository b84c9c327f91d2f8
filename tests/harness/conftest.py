import pytest


@pytest.fixture(scope="package")
def local_ray():
    """One local Ray instance for the harness tests that run work on it (the commands find it connected)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield ray
    ray.shutdown()
