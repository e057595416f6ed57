"""The short closed-loop scenario the tests run: a 30-degree in-plane insertion in the phantom, 30 mm
deep at 2 mm/s, seed 3 unless a test says otherwise. One builder, so that a test states only what it changes (tracker, clock,
drives, output) and every test runs the same insertion.

    short_scenario("stray", tracker="simulated", clock={"mode": "realtime", "cycles_per_frame": 1},
                   drives=multicast_drives(bus, mock_process=True))
"""
from __future__ import annotations


def _value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def _table(name: str, values: dict) -> str:
    return f"[{name}]\n" + "".join(f"{key} = {_value(value)}\n" for key, value in values.items())


def short_scenario(name: str = "short", *, seed: int = 3, tracker: str = "simulated", duration: float = 12.0,
                   world: dict | None = None, insertion: dict | None = None, clock: dict | None = None,
                   drives: dict | None = None, video: bool | None = False, extra: str = "") -> str:
    """The scenario TOML text. `world`, `insertion` and `clock` add keys to (or change) those tables,
    `drives` is the `[drives]` table (none: the defaults), `video` the `[output]` one (None: the
    default), `extra` is appended ([[injections]] ...)."""
    text = f'name = "{name}"\nseed = {seed}\n'
    text += _table("world", {"medium": "phantom", "case": "in_plane_moving", "insertion_angle_deg": 30.0,
                             **(world or {})})
    text += _table("insertion", {"speed": 0.002, "target_depth": 0.03, "start_delay": 0.3, **(insertion or {})})
    text += _table("tracker", {"kind": tracker})
    text += _table("clock", {**(clock or {}), "duration": duration})
    if drives:
        text += _table("drives", drives)
    if video is not None:
        text += _table("output", {"video": video})
    return text + extra


def multicast_drives(bus, **keys) -> dict:
    """`[drives]` over CANopen on the tests' own udp_multicast bus (the conftest's `multicast_bus`)."""
    return {"transport": "canopen", "interface": "udp_multicast", "channel": bus.channel, "port": bus.port, **keys}
