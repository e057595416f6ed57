"""Configuration of the stage bus and its axes (SI units; counts only where the drive speaks them).

The bus is pure configuration: `interface = "virtual"` for tests and dry runs in one process,
`"udp_multicast"` for dry runs across processes on this machine (loopback only), `"socketcan"` with `channel = "can0"` (or `vcan0`) for hardware, or any other python-can interface.
Nothing in the driver code looks at which one it is.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import Field, field_validator, model_validator

from needle.config import StrictModel
from needle.types import AXES

DEFAULT_EDS = Path(__file__).resolve().parent.parent / "mock" / "cia402_drive.eds"
UDP_MULTICAST_PORT = 43113      # python-can's default udp_multicast port


class BusConfig(StrictModel):
    interface: str = Field("virtual", description="python-can interface name: virtual, socketcan, pcan, ...")
    channel: str = Field("needle-can0", description="python-can channel: a virtual bus name, can0, vcan0, ...")
    bitrate: int = Field(1_000_000, gt=0, description="bit/s (ignored by virtual and socketcan)")
    port: Optional[int] = Field(None, ge=1, le=65535,
                                description="udp_multicast: UDP port (default 43113); the master claims it for the "
                                            "run, so runs side by side need different ports")

    def connect_kwargs(self) -> dict:
        """Keyword arguments for python-can's Bus."""
        kwargs = {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate}
        if self.port is not None:
            kwargs["port"] = self.port
        return kwargs

    def open(self, claim: bool = False):
        """The python-can bus. `udp_multicast` is the project's loopback-only bus in python-can's wire
        format (drivers/can/loopback_bus.py), never python-can's own, which listens on every interface;
        `claim`: the run's master holds the port, so a second run on it is refused."""
        if self.interface == "udp_multicast":
            from needle.drivers.can.loopback_bus import LoopbackMulticastBus
            return LoopbackMulticastBus(self.channel, self.port or UDP_MULTICAST_PORT, claim=claim)
        import can
        return can.Bus(**self.connect_kwargs())

    def ensure_free(self) -> None:
        """udp_multicast: refuse now (before a run makes its folder) a port that another run holds."""
        if self.interface == "udp_multicast":
            from needle.drivers.can.loopback_bus import claim_port
            claim_port(self.port or UDP_MULTICAST_PORT).close()


class DriveSettings(StrictModel):
    """What the master must know about one axis' drive, besides its name and node id: scaling, limits,
    supervision windows, homing, position mode and the drive's EDS (any CiA 402 drive)."""

    counts_per_metre: float = Field(1.0e6, gt=0, description="encoder/target scaling: counts per metre")
    invert: bool = Field(False, description="drive counts grow opposite to the axis' positive direction")
    soft_limit_min: float = Field(-0.09, description="software position limit, m (setpoints are clamped)")
    soft_limit_max: float = Field(0.19, description="software position limit, m")
    following_error_window: float = Field(0.002, gt=0, description="m; drive faults beyond it (0x6065)")
    following_error_timeout: float = Field(0.02, ge=0, description="s the window may be exceeded (0x6066)")
    quick_stop_deceleration: float = Field(0.2, gt=0, description="m/s^2 (0x6085)")
    profile_velocity: float = Field(0.01, gt=0, description="m/s, profile position fallback (0x6081)")
    profile_acceleration: float = Field(0.1, gt=0, description="m/s^2, profile position fallback (0x6083)")
    homing_method: int = Field(35, ge=-128, le=127, description="CiA 402 homing method (0x6098): 35/37 current "
                                                                "position, 17/18 negative/positive limit switch")
    homing_speed: float = Field(0.005, gt=0, description="m/s while searching the switch (0x6099:1)")
    eds: Optional[Path] = Field(None, description="the drive's EDS file (default: the shipped mock EDS); a "
                                                  "relative path is taken from the current directory")
    mode: Optional[Literal["csp", "pp"]] = Field(None, description="this axis' position mode (default: the "
                                                                  "bus' mode)")
    vendor_id: Optional[int] = Field(None, ge=0, description="expected identity 0x1018:1 (checked at start)")
    product_code: Optional[int] = Field(None, ge=0, description="expected identity 0x1018:2 (checked at start)")

    @field_validator("eds")
    @classmethod
    def _eds_exists(cls, path: Optional[Path]) -> Optional[Path]:
        if path is not None and not path.is_file():
            raise ValueError(f"EDS file not found: {path} (give the path to the drive's .eds file)")
        return path

    @model_validator(mode="after")
    def _limits_ordered(self):
        if self.soft_limit_min >= self.soft_limit_max:
            raise ValueError(f"soft_limit_min ({self.soft_limit_min}) must be below soft_limit_max "
                             f"({self.soft_limit_max})")
        return self


class AxisConfig(DriveSettings):
    name: Literal["needle", "probe_x", "probe_y", "probe_z"]
    node_id: int = Field(ge=1, le=127)

    def to_counts(self, metres: float) -> int:
        return int(round((-metres if self.invert else metres) * self.counts_per_metre))

    def to_metres(self, counts: float) -> float:
        value = counts / self.counts_per_metre
        return -value if self.invert else value


def default_node_id(name: str) -> int:
    """Node ids 1..4 in axis order, for drives whose configuration names none."""
    return AXES.index(name) + 1


def default_axes() -> tuple[AxisConfig, ...]:
    return tuple(AxisConfig(name=name, node_id=default_node_id(name)) for name in AXES)


class AxisDriveSection(DriveSettings):
    """One axis' drive as a scenario gives it (`[drives.axes.<axis>]`); what is left out keeps its
    default (node id: 1..4 in axis order; soft limits: the control layer's position limits)."""

    node_id: Optional[int] = Field(None, ge=1, le=127, description="CANopen node id (default: 1..4 in the "
                                                                  "order needle, probe_x, probe_y, probe_z)")

    def axis_config(self, name: str, soft_limits: tuple[float, float]) -> AxisConfig:
        values = self.model_dump(exclude_unset=True)
        values["node_id"] = self.node_id or default_node_id(name)
        values.setdefault("soft_limit_min", soft_limits[0])
        values.setdefault("soft_limit_max", soft_limits[1])
        return AxisConfig(name=name, **values)


class StageBusConfig(StrictModel):
    bus: BusConfig = Field(default_factory=BusConfig)
    axes: tuple[AxisConfig, ...] = Field(default_factory=default_axes)
    cycle_period: float = Field(0.01, gt=0, description="s between SYNCs (CSP interpolation period)")
    mode: Literal["csp", "pp"] = Field("csp", description="cyclic synchronous position, or profile "
                                                          "position as the fallback")
    velocity_feedforward: bool = Field(True, description="send the setpoint velocity as 0x60B1 (RPDO2)")
    heartbeat_period: float = Field(0.05, gt=0, description="s, drive heartbeat producer time (0x1017)")
    heartbeat_timeout: float = Field(0.15, gt=0, description="s without a heartbeat before the axis "
                                                             "is declared lost")
    max_missed_cycles: int = Field(3, ge=1, description="consecutive cycles without fresh TPDOs before a "
                                                        "PDO timeout fault")
    pdo_wait: float = Field(0.25, gt=0, description="sim clock only: wall seconds the master waits for a "
                                                    "cycle's TPDOs before counting them missing")
    sdo_timeout: float = Field(0.5, gt=0, description="s per SDO response")
    configure_pdos: bool = Field(True, description="write the PDO layout to the drives by SDO at start")
    stopped_velocity: float = Field(1e-4, gt=0, description="m/s below which an axis counts as stopped")

    @model_validator(mode="after")
    def _check(self):
        names = [a.name for a in self.axes]
        ids = [a.node_id for a in self.axes]
        if len(set(names)) != len(names):
            raise ValueError(f"axes: duplicate axis name in {names}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"axes: duplicate node_id in {ids}")
        if self.heartbeat_timeout <= self.heartbeat_period:
            raise ValueError(f"heartbeat_timeout ({self.heartbeat_timeout}) must exceed heartbeat_period "
                             f"({self.heartbeat_period})")
        return self

    def axis(self, name: str) -> AxisConfig:
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise KeyError(name)
