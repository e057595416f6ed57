"""Control settings load from TOML, are validated, and name the bad key."""
from __future__ import annotations

import numpy as np
import pytest

from needle.config import loads_toml
from needle.errors import ConfigError

from needle.control.config import ControlConfig


def test_defaults_are_consistent():
    config = ControlConfig()
    assert np.linalg.norm(config.needle.direction) == pytest.approx(1.0)
    lo, hi = config.supervisor.insertion_speed_range
    assert lo <= config.supervisor.insertion_speed <= hi <= config.limits.needle.max_velocity


def test_toml_overrides_and_normalises():
    config = loads_toml("""
[needle]
direction = [3.0, 0.0, 4.0]
[mpc]
horizon = 12
solver = "qpoases"
[supervisor]
insertion_speed = 0.002
""", ControlConfig)
    assert config.needle.direction == pytest.approx((0.6, 0.0, 0.8))
    assert config.mpc.horizon == 12 and config.mpc.solver == "qpoases"


@pytest.mark.parametrize("text,key", [
    ("[mpc]\nhorizont = 10\n", "mpc.horizont"),
    ("[supervisor]\ninsertion_speed = 0.02\n", "insertion_speed"),
    ("[limits.needle]\nposition_min = 0.1\nposition_max = 0.0\nmax_velocity = 0.01\nmax_acceleration = 0.1\n"
     "max_jerk = 1.0\n", "position_min"),
    ("[estimator]\nmax_observation_age = 2.0\n", "encoder_history"),
    ("[needle]\ndirection = [0.0, 0.0, 0.0]\n", "needle.direction"),
])
def test_bad_values_name_the_key(text, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        loads_toml(text, ControlConfig, source="scenario.toml")
