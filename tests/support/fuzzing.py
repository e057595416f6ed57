"""The property-based tests' shared hypothesis settings: 40 examples each, no per-example deadline
(these machines are shared and noisy), and function-scoped fixtures (tmp_path) allowed."""
from hypothesis import HealthCheck, settings

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
