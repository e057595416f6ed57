"""Per-axis drive configuration in scenarios ([drives.axes.<axis>]) and the master's checks of a
drive's EDS: every mistake is one line naming the file or axis, the key or object, and the fix."""
from __future__ import annotations

from pathlib import Path

import canopen
import pytest

from needle.config import loads_toml
from needle.control.config import ControlConfig
from needle.drivers.can import cia402 as ds
from needle.drivers.can import pdo_layout
from needle.drivers.can.errors import DriveError
from needle.errors import ConfigError
from needle.scenarios.schema import Scenario
from needle.drivers.stages.canopen import stage_bus_config

E35 = Path(__file__).parent / "peers" / "e35.eds"


def scenario(text: str) -> Scenario:
    return loads_toml(text, Scenario, source="test.toml")


def test_defaults_node_ids_one_to_four_and_control_limits():
    s = scenario('[drives]\ntransport = "canopen"\n')
    config = stage_bus_config(s.drives, 0.01, s.control.limits)
    assert [a.node_id for a in config.axes] == [1, 2, 3, 4]
    needle = config.axis("needle")
    limits = ControlConfig().limits.needle
    assert (needle.soft_limit_min, needle.soft_limit_max) == (limits.position_min, limits.position_max)
    assert needle.eds is None and needle.counts_per_metre == 1e6


def test_axis_table_reaches_the_master_configuration():
    s = scenario(f'''
[drives]
transport = "canopen"
mocks = ["probe_x", "probe_y", "probe_z"]
mode = "pp"
[drives.axes.needle]
node_id = 17
eds = "{E35}"
counts_per_metre = 4096.0
invert = true
homing_method = 17
soft_limit_min = 0.001
soft_limit_max = 0.1
mode = "csp"
vendor_id = 255
''')
    config = stage_bus_config(s.drives, 0.01, s.control.limits)
    needle = config.axis("needle")
    assert (needle.node_id, needle.eds, needle.counts_per_metre, needle.invert, needle.homing_method) == \
        (17, E35, 4096.0, True, 17)
    assert (needle.soft_limit_min, needle.soft_limit_max, needle.mode, needle.vendor_id) == (0.001, 0.1, "csp", 255)
    assert config.mode == "pp" and config.axis("probe_x").node_id == 2
    assert needle.to_counts(0.01) == -41                 # inverted, 4096 counts per metre


@pytest.mark.parametrize("table, expected", [
    ('[drives.axes.probe_q]\nnode_id = 3', "drives.axes.probe_q"),
    ('[drives.axes.needle]\nnode_id = 2', "node id 2 is used by more than one axis (needle, probe_x)"),
    ('[drives.axes.needle]\nnode_id = 200', "drives.axes.needle.node_id': got 200, allowed: <= 127"),
    ('[drives.axes.needle]\neds = "no/such.eds"', "EDS file not found: no/such.eds"),
    (f'[drives]\nmocks = ["needle"]\n[drives.axes.needle]\neds = "{E35}"', "served by a mock drive"),
    ('[drives.axes.needle]\nsoft_limit_min = 0.1\nsoft_limit_max = 0.05', "must be below soft_limit_max"),
    ('[drives.axes.needle]\nmode = "velocity"', "allowed: 'csp' or 'pp'"),
    ('[drives.axes.needle]\ninvert = "yes"', "expected true or false"),
    ('[drives.axes.needle]\nnode = 3', "unknown key 'drives.axes.needle.node'"),
])
def test_bad_drive_tables_are_one_line_errors(table, expected):
    with pytest.raises(ConfigError) as error:
        scenario(table)
    message = str(error.value)
    assert "\n" not in message and message.startswith("test.toml:") and expected in message, message


def _od(text: str, tmp_path: Path):
    path = tmp_path / "drive.eds"
    path.write_text(text)
    return canopen.import_od(str(path), 1)


def test_layout_check_names_an_unmappable_object(tmp_path):
    text = E35.read_text()
    section = text.index("[607A]")
    end = text.index("[", section + 1)
    text = text[:section] + text[section:end].replace("PDOMapping=0x1", "PDOMapping=0x0") + text[end:]
    od = _od(text, tmp_path)
    layout = pdo_layout.wanted_layout(od, feedforward=True)
    with pytest.raises(DriveError) as error:
        pdo_layout.check_writable_layout(od, layout, "axis 'needle' (node 1, drive.eds)")
    assert str(error.value) == ("axis 'needle' (node 1, drive.eds): 0x607A (target position) is not PDO-mappable "
                                "in the EDS (RPDO1 must carry it)")


def test_layout_check_names_a_missing_object_and_a_missing_pdo(tmp_path):
    od = canopen.import_od(str(E35), 1)
    del od[0x606C]
    with pytest.raises(DriveError, match=r"the EDS has no 0x606C \(velocity actual\), which TPDO2 must carry"):
        pdo_layout.check_writable_layout(od, pdo_layout.wanted_layout(od, True), "axis")
    od = canopen.import_od(str(E35), 1)
    del od[0x1801]
    with pytest.raises(DriveError, match=r"the EDS has no TPDO2 \(objects 0x1801/0x1A01\)"):
        pdo_layout.check_writable_layout(od, pdo_layout.wanted_layout(od, True), "axis")


def test_sync_echo_and_feed_forward_only_where_the_drive_has_them():
    e35 = canopen.import_od(str(E35), 1)
    mock = canopen.import_od(str(Path(ds.__file__).parent.parent / "mock" / "cia402_drive.eds"), 1)
    assert not pdo_layout.has_sync_echo(e35) and pdo_layout.has_sync_echo(mock)
    assert pdo_layout.wanted_layout(e35, True).rpdo == {1: (ds.CONTROLWORD, ds.TARGET_POSITION)}
    assert pdo_layout.wanted_layout(mock, True).rpdo[2] == (ds.VELOCITY_OFFSET,)
    assert 2 not in pdo_layout.wanted_layout(mock, False).rpdo
    # another vendor's 0x2010 is not the echo
    e35.add_object(canopen.objectdictionary.ODVariable("Vendor thing", ds.SYNC_COUNTER_ECHO))
    assert not pdo_layout.has_sync_echo(e35)


def test_canopen_api_the_master_relies_on():
    """canopen internals the master and the peer use; if canopen changes them this fails first."""
    node = canopen.LocalNode(1, str(E35))
    assert hasattr(node, "data_store") and hasattr(node, "add_write_callback")
    pdo = node.tpdo[1]
    for name in ("map", "enabled", "cob_id", "predefined_cob_id", "trans_type", "data", "callbacks"):
        assert hasattr(pdo, name), name
    assert canopen.nmt.COMMAND_TO_STATE[129] == 0 and canopen.nmt.COMMAND_TO_STATE[130] == 0


def test_layout_check_needs_enough_writable_mapping_entries():
    od = canopen.import_od(str(E35), 1)
    mapping = od[0x1A00]
    for sub in list(mapping.subindices.values()):
        if sub.subindex > 0:
            sub.access_type = "const"
    with pytest.raises(DriveError, match=r"TPDO1's mapping \(0x1A00\) has 0 writable entries, the master needs 2"):
        pdo_layout.check_writable_layout(od, pdo_layout.wanted_layout(od, True), "axis")


REPO = Path(__file__).resolve().parents[2]


def _readme_drive_example() -> str:
    """The indented TOML under the README's 'Real drives: what a scenario must say'."""
    section = (REPO / "README.md").read_text().split("### Real drives: what a scenario must say", 1)[1]
    lines, started = [], False
    for line in section.splitlines():
        if line.startswith("    [drives]"):
            started = True
        if started:
            if line and not line.startswith("    "):
                break
            lines.append(line[4:])
    assert lines, "the README's hardware section has no [drives] example"
    return "\n".join(lines)


def test_the_readme_hardware_example_is_a_valid_drive_table():
    text = _readme_drive_example().replace('"path/to/drive.eds"', f'"{E35}"')
    s = scenario(text)
    config = stage_bus_config(s.drives, 0.01, s.control.limits)
    needle = config.axis("needle")
    assert (s.drives.interface, s.drives.channel, s.drives.mocks) == ("socketcan", "can0", ())
    assert (needle.node_id, needle.eds, needle.counts_per_metre, needle.mode) == (11, E35, 200000.0, "csp")
    assert (needle.vendor_id, needle.product_code, needle.soft_limit_max) == (0xFF, 0x1, 0.12)
    assert [a.node_id for a in config.axes] == [11, 2, 3, 4]


def test_the_dry_run_scenario_names_four_e35_drives(monkeypatch):
    from needle.scenarios.schema import load_scenario

    monkeypatch.chdir(REPO)          # its EDS paths are relative to the repository, where the README runs it
    s = load_scenario(REPO / "tests" / "drivers" / "peers" / "e35-dry-run.toml")
    config = stage_bus_config(s.drives, s.drive_cycle, s.control.limits, simulated=False)
    assert (s.clock.mode, s.drives.transport, s.drives.interface, s.drives.mocks) == \
        ("realtime", "canopen", "udp_multicast", ())
    assert [(a.node_id, a.eds.name, a.counts_per_metre, a.invert) for a in config.axes] == [
        (11, "e35.eds", 200000.0, False), (12, "e35.eds", 200000.0, False), (13, "e35.eds", 200000.0, True),
        (14, "e35.eds", 200000.0, False)]
