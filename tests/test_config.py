"""TOML configuration: unknown keys and bad values are rejected with file, key and what is allowed."""
from typing import Literal

import pytest
from pydantic import Field

from needle.config import StrictModel, load_toml
from needle.errors import ConfigError


class Inner(StrictModel):
    speed_mm_s: float = Field(1.0, gt=0, le=5)


class Example(StrictModel):
    medium: Literal["phantom", "tissue"] = "phantom"
    inner: Inner = Inner()


def write(tmp_path, text):
    path = tmp_path / "example.toml"
    path.write_text(text)
    return path


def test_valid_file_loads(tmp_path):
    cfg = load_toml(write(tmp_path, 'medium = "tissue"\n[inner]\nspeed_mm_s = 2.0\n'), Example)
    assert cfg.medium == "tissue" and cfg.inner.speed_mm_s == 2.0


def test_unknown_key_names_file_and_key(tmp_path):
    path = write(tmp_path, "[inner]\nspeed = 2.0\n")
    with pytest.raises(ConfigError) as err:
        load_toml(path, Example)
    assert str(path) in str(err.value) and "inner.speed" in str(err.value) and "unknown key" in str(err.value)


def test_bad_choice_names_allowed_values(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_toml(write(tmp_path, 'medium = "water"\n'), Example)
    assert "medium" in str(err.value) and "phantom" in str(err.value) and "tissue" in str(err.value)


def test_out_of_range_names_bound(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_toml(write(tmp_path, "[inner]\nspeed_mm_s = 9.0\n"), Example)
    assert "inner.speed_mm_s" in str(err.value) and "<= 5" in str(err.value)


def test_missing_file_and_bad_syntax(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_toml(tmp_path / "absent.toml", Example)
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(write(tmp_path, "medium = \n"), Example)


class Switches(StrictModel):
    video: bool = True


@pytest.mark.parametrize("text", ['video = "no"', "video = 0", 'video = "true"'])
def test_booleans_must_be_true_or_false(tmp_path, text):
    with pytest.raises(ConfigError, match="video.*expected true or false"):
        load_toml(write(tmp_path, text + "\n"), Switches)
    assert load_toml(write(tmp_path, "video = false\n"), Switches).video is False
