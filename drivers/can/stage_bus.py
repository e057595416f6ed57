"""The CANopen master for the stage axes: one bus, SYNC-driven CSP, supervision and fault reaction.

One `cycle()` is one control period:
  1. RPDOs of every axis (controlword, target position, velocity offset) for the coming SYNC,
  2. SYNC (with the CiA 301 counter, so every TPDO value can be tied to the SYNC it answers),
  3. sim clock: wait until every axis' TPDOs of this SYNC are in (python-can's virtual bus delivers
     in background threads; waiting makes a simulated run deterministic). Wall clock: no wait, the
     latest values are used and marked STALE when older than the cycle,
  4. EncoderSamples + supervision (heartbeat watchdog, PDO timeouts, frozen encoder, drive faults).

Every fault (heartbeat loss, EMCY, drive fault, PDO timeout, frozen encoder) is logged as a
`needle.events.Fault` and answered the same way: quick stop of every axis, sent at once (not at the
next cycle), and no motion command accepted until `reset_faults()`. An interface that refuses to
send (python-can CanError: bus-off, interface down) is the fault BUS_ERROR: nothing reaches the
drives any more, so they keep their last setpoint (CSP without new targets holds position; real
drives also quick-stop on their own communication watchdog, 0x6007), and every axis is latched.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Iterable, Optional

import can
import canopen

from needle.drivers.can import cia402 as ds
from needle.drivers.can.axis import Cia402Axis
from needle.drivers.can.clock import WallClock, is_simulated
from needle.drivers.can.config import StageBusConfig
from needle.drivers.can.errors import DriveError, MotionRefused
from needle.drivers.can.message_screen import SDO_REQUEST_BASE, MessageScreen
from needle.drivers.can.watchdog import HeartbeatWatchdog
from needle.types import EncoderSample
from needle.events import Event, Fault, Severity

REACTION = "quick stop of every axis"
NMT_OPERATIONAL = 5


class StageBus:
    def __init__(self, config: StageBusConfig | None = None, clock=None,
                 on_event: Optional[Callable[[Event], None]] = None):
        self.config = config or StageBusConfig()
        self.clock = clock or WallClock()
        self.simulated = is_simulated(self.clock)
        self.on_event = on_event
        self.events: list[Event] = []
        self._lock = threading.RLock()           # send path + fault latch
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.1   # receive-thread poll: bounds how long close() waits
        self.screen = MessageScreen()          # malformed / foreign frames -> events (see message_screen)
        self.network.listeners.append(self.screen)
        bus = self.config.bus
        try:
            # the master claims the bus (udp_multicast: its port), so a second run on it is refused here
            self.network.bus = bus.open(claim=True)
            self.network.connect()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriveError(f"CAN bus {bus.interface}:{bus.channel}: cannot open ({exc})") from None
        self.screen.watch(self.network.bus)
        self.axes: dict[str, Cia402Axis] = {}
        self._by_node: dict[int, Cia402Axis] = {}
        for axis_config in self.config.axes:
            axis = Cia402Axis(axis_config, self.config, self.network)
            self.axes[axis.name] = axis
            self._by_node[axis_config.node_id] = axis
        self.watchdog = HeartbeatWatchdog(self.config.heartbeat_timeout, self.clock, self._on_heartbeat_lost)
        self._counter = 0
        self._sync_times: dict[int, float] = {}
        self.started = False
        self.closing = False
        self.cycles = 0
        self.first_fault_time: Optional[float] = None
        self.stopped_time: Optional[float] = None
        self.bus_error: Optional[str] = None     # why the interface stopped sending, once it has
        # sim clock: wall seconds to wait for a cycle's TPDOs (shortened while TPDOs are known to be
        # lost, so that a simulated burst costs no wall time)
        self._pdo_wait = self.config.pdo_wait

    # --- life cycle --------------------------------------------------------------------------
    def start(self) -> None:
        """Configure every drive by SDO, start PDOs (NMT OPERATIONAL) and arm the heartbeat watchdog."""
        for axis in self.axes.values():
            identity = axis.read_identity()
            axis.configure()
            skipped = "; not in its EDS, left as the drive has them: " + ", ".join(
                f"0x{index:04X}" for index in dict.fromkeys(axis.skipped)) if axis.skipped else ""
            echo = "SYNC counter echo" if axis._echo else "freshness from TPDO arrival after the SYNC"
            self._log(Event(self.clock.now(), f"drivers.can.{axis.name}", "DRIVE_IDENTITY",
                            f"{axis.who}: {identity.describe()}; {echo}{skipped}",
                            Severity.WARNING if axis.skipped else Severity.INFO,
                            {"vendor_id": identity.vendor_id, "product_code": identity.product_code,
                             "revision": identity.revision, "serial": identity.serial,
                             "device_type": identity.device_type, "supported_modes": identity.supported_modes,
                             "rpdo": {str(k): list(v) for k, v in axis.layout.rpdo.items()},
                             "tpdo": {str(k): list(v) for k, v in axis.layout.tpdo.items()},
                             "skipped": sorted(set(axis.skipped))}))
            node = axis.node
            node.nmt.add_heartbeat_callback(lambda state, a=axis: self._on_heartbeat(a, state))
            node.emcy.add_callback(lambda emcy, a=axis: self._on_emcy(a, emcy))
        self.watchdog.arm(self._by_node)
        for axis in self.axes.values():
            tpdos = {pdo.cob_id: sum(var.length for var in pdo.map) // 8
                     for pdo in axis.node.tpdo.map.values() if pdo.enabled}
            self.screen.expect(axis.config.node_id, axis.name, tpdos)
            self.screen.own([pdo.cob_id for pdo in axis.node.rpdo.map.values() if pdo.enabled]
                            + [SDO_REQUEST_BASE + axis.config.node_id])
        for axis in self.axes.values():
            axis.node.nmt.state = "OPERATIONAL"
        self.started = True
        if not self.simulated:
            self.watchdog.start_thread()

    def close(self, park_timeout: float = 1.0, each_cycle: Optional[Callable[[dict], None]] = None) -> None:
        """Leave the drives SWITCH ON DISABLED (braked to standstill first), then NMT PRE-OPERATIONAL.
        `each_cycle`: as for run_until (a sim-clock caller steps its world there)."""
        self.watchdog.stop_thread()
        self.closing = True       # the drives now leave OPERATIONAL because we told them to: no fault
        try:
            if self.started and self.bus_error is None:
                self._park(park_timeout, each_cycle)
            if self.started:
                for axis in self.axes.values():
                    axis.node.nmt.state = "PRE-OPERATIONAL"
        except (can.CanError, RuntimeError):
            pass
        try:
            self.network.disconnect()
        except Exception as exc:    # noqa: BLE001 - the run's end (metrics, report) must not depend on it
            # canopen re-raises what ended the receive thread; the drives are parked or latched by now
            self._log(Event(self.clock.now(), "drivers.can", "BUS_CLOSE_FAILED",
                            f"closing the CAN bus: {type(exc).__name__}: {exc}", Severity.WARNING))

    def _park(self, timeout: float, each_cycle) -> None:
        for axis in self.axes.values():
            axis.park()
        resting = (ds.SWITCH_ON_DISABLED, ds.FAULT)
        parked = self.run_until(lambda: all(a.state in resting or a.feedback is None for a in self.axes.values()),
                                timeout, each_cycle)
        states = ", ".join(f"{a.name}: {a.state}" for a in self.axes.values())
        self._log(Event(self.clock.now(), "drivers.can", "PARKED" if parked else "PARK_INCOMPLETE",
                        f"closing: {states}", Severity.INFO if parked else Severity.WARNING))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- the sim clock's wait for TPDOs ---------------------------------------------------------
    @property
    def pdo_wait(self) -> float:
        """Sim clock: wall seconds a cycle waits for its TPDOs (config.pdo_wait unless shortened)."""
        return self._pdo_wait

    def shorten_pdo_wait(self, seconds: float) -> None:
        """Wait at most `seconds` for a cycle's TPDOs until `restore_pdo_wait()`: for a stretch in
        which some are known not to come (a fault injection's loss or delay burst), so that each
        such cycle does not wait the full config.pdo_wait. Never lengthens the wait."""
        self._pdo_wait = min(self._pdo_wait, seconds)

    def restore_pdo_wait(self) -> None:
        self._pdo_wait = self.config.pdo_wait

    # --- fault injection ------------------------------------------------------------------------
    def simulate_bus_off(self) -> None:
        """The interface goes bus-off, as a CAN controller does after too many transmit errors: from
        now on every send raises python-can's CanOperationError, the way a real interface reports it."""
        def refuse(msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full: the controller is bus-off")

        self.network.bus.send = refuse

    # --- the control cycle ---------------------------------------------------------------------
    def cycle(self) -> dict[str, EncoderSample]:
        if not self.started:
            raise DriveError("StageBus.cycle(): call start() first")
        now = self.clock.now()
        self._counter = self._counter % 240 + 1     # CiA 301 SYNC counter 1..overflow (0x1019)
        counter = self._counter
        self._sync_times[counter] = now
        self._sync_times.pop((counter + 120 - 1) % 240 + 1, None)   # forget counters half a wrap old
        with self._lock:
            try:
                for axis in self.axes.values():
                    axis.write_rpdos()
                    axis.sync_sent(counter)
                self.network.sync.transmit(counter)
            except can.CanError as exc:
                self._on_bus_error(exc, now)
        if self.simulated and self.bus_error is None:
            deadline = time.monotonic() + self._pdo_wait
            for axis in self.axes.values():
                axis.wait_for(counter, deadline - time.monotonic())
        samples: dict[str, EncoderSample] = {}
        for axis in self.axes.values():
            sample, faults = axis.finish_cycle(counter, self._sync_times, now, 0 if self.simulated else 1)
            if sample is not None:
                samples[axis.name] = sample
            for fault in faults:
                self._raise_fault(axis, fault.code, fault.message, fault.data, now)
        if self.simulated:
            self.watchdog.check(now)
        for code, message, data in self.screen.drain():
            self._log(Event(now, "drivers.can", code, message, Severity.WARNING, data))
        self.cycles += 1
        if self.first_fault_time is not None and self.stopped_time is None and self.all_stopped():
            self.stopped_time = now
            self._log(Event(now, "drivers.can", "ALL_AXES_STOPPED",
                            f"every axis stopped {1e3 * (now - self.first_fault_time):.1f} ms after the fault "
                            "was detected", Severity.INFO, {"after_detection_s": now - self.first_fault_time}))
        return samples

    def run_until(self, done: Callable[[], bool], timeout: float,
                  each_cycle: Optional[Callable[[dict], None]] = None) -> bool:
        """Cycle until `done()` or `timeout` seconds on the bus clock. With a sim clock this advances
        the clock by one period per cycle; with the wall clock it paces the cycles in real time."""
        period = self.config.cycle_period
        t_end = self.clock.now() + timeout
        next_deadline = time.monotonic()
        while True:
            samples = self.cycle()
            if each_cycle is not None:
                each_cycle(samples)
            if done():
                return True
            if self.clock.now() >= t_end:
                return False
            if self.simulated:
                self.clock.advance(period)
            else:
                next_deadline += period
                delay = next_deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_deadline = time.monotonic()

    # --- commands ------------------------------------------------------------------------------
    def enable(self, timeout: float = 1.0, axes: Iterable[str] | None = None) -> None:
        chosen = [self.axes[name] for name in (axes or self.axes)]
        for axis in chosen:
            if axis.fault_latched or axis.quick_stop_latched:
                raise MotionRefused(f"axis '{axis.name}': cannot enable with a latched fault/quick stop; "
                                    "call reset_faults() first")
            axis.enable()
        if not self.run_until(lambda: all(a.state == ds.OPERATION_ENABLED for a in chosen), timeout):
            states = ", ".join(f"{a.name}: {a.state}" for a in chosen)
            raise DriveError(f"axes did not reach OPERATION ENABLED within {timeout} s ({states})")
        self._log(Event(self.clock.now(), "drivers.can", "ENABLED",
                        "OPERATION ENABLED: " + ", ".join(a.name for a in chosen)))

    def disable(self, timeout: float = 1.0) -> bool:
        for axis in self.axes.values():
            axis.disable()
        return self.run_until(lambda: all(a.state in (ds.SWITCH_ON_DISABLED, ds.FAULT)
                                          for a in self.axes.values()), timeout)

    def set_target(self, axis: str, position: float, velocity: float = 0.0) -> None:
        """Position setpoint (m) + velocity feed-forward (m/s) for the next SYNC; raises MotionRefused
        while the axis is not enabled or a fault / quick stop is latched."""
        with self._lock:
            driver = self.axes[axis]
            was_clamped = driver._clamped
            driver._clamped = driver.set_target(position, velocity)
        if driver._clamped and not was_clamped:
            self._log(Event(self.clock.now(), f"drivers.can.{axis}", "SETPOINT_CLAMPED",
                            f"axis '{axis}': setpoint {position * 1e3:.3f} mm clamped to the software limits",
                            Severity.WARNING, {"position": position}))

    def command(self, command) -> None:
        """Apply a control.StageCommand (duck-typed: axis, position, velocity)."""
        self.set_target(command.axis, command.position, command.velocity)

    def home(self, timeout: float = 5.0, axes: Iterable[str] | None = None) -> None:
        """CiA 402 homing (method from each AxisConfig), then back to the configured cyclic mode."""
        chosen = [self.axes[name] for name in (axes or self.axes)]
        for axis in chosen:
            axis.start_homing()
        ok = self.run_until(lambda: all(a.homing_done or a.homing_failed for a in chosen), timeout)
        failed = [a.name for a in chosen if not a.homing_done]
        for axis in chosen:
            axis.finish_homing(succeeded=axis.homing_done)
        if not ok or failed:
            raise DriveError(f"homing did not complete within {timeout} s for: {', '.join(failed)}")
        self._log(Event(self.clock.now(), "drivers.can", "HOMED", "homed: " + ", ".join(a.name for a in chosen)))

    def quick_stop_all(self, reason: str = "operator") -> None:
        with self._lock:
            for axis in self.axes.values():
                axis.latch_quick_stop()
            self._send_quick_stops()
        self._log(Event(self.clock.now(), "drivers.can", "QUICK_STOP", f"quick stop of every axis ({reason})",
                        Severity.WARNING))

    def reset_faults(self) -> None:
        """Acknowledge every latched fault: drives in FAULT get a fault-reset edge, all axes go to
        SWITCH ON DISABLED; call enable() again to resume motion."""
        with self._lock:
            for axis in self.axes.values():
                axis.request_fault_reset()
            self.first_fault_time = None
            self.stopped_time = None
        # every node gets a fresh full timeout: one that is still silent faults again
        self.watchdog.arm(self._by_node)
        self._log(Event(self.clock.now(), "drivers.can", "FAULT_RESET", "faults acknowledged by the operator"))

    # --- status ----------------------------------------------------------------------------------
    def all_stopped(self) -> bool:
        return all(axis.is_stopped() for axis in self.axes.values())

    @property
    def faulted(self) -> bool:
        return any(axis.fault_latched for axis in self.axes.values())

    def faults(self) -> list[Fault]:
        return [e for e in self.events if isinstance(e, Fault)]

    # --- fault handling ----------------------------------------------------------------------------
    def _log(self, event: Event) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _raise_fault(self, axis: Cia402Axis, code: str, message: str, data: dict, t: float) -> None:
        with self._lock:
            if self.first_fault_time is None:
                self.first_fault_time = t
                self.stopped_time = None
            axis.latch_fault(code)
            for other in self.axes.values():
                other.latch_quick_stop()
            self._send_quick_stops()
        self._log(Fault(t, f"drivers.can.{axis.name}", code, message, data=dict(data), reaction=REACTION))

    def _send_quick_stops(self) -> None:
        """Out-of-cycle quick-stop RPDOs to every drive (a dead interface is a BUS_ERROR fault)."""
        if self.bus_error is not None:
            return
        try:
            for axis in self.axes.values():
                axis.send_quick_stop_now()
        except can.CanError as exc:
            self._on_bus_error(exc, self.clock.now())

    def _on_bus_error(self, exc: Exception, t: float) -> None:
        """The interface refused a frame (bus-off, error passive, interface down): report it once,
        latch every axis; nothing is sent on this bus again until the master is restarted."""
        if self.bus_error is not None:
            return
        self.bus_error = str(exc) or type(exc).__name__
        if self.first_fault_time is None:
            self.first_fault_time = t
            self.stopped_time = None
        for axis in self.axes.values():
            axis.latch_fault("BUS_ERROR")
        bus = self.config.bus
        self._log(Fault(t, "drivers.can", "BUS_ERROR", f"CAN interface {bus.interface}:{bus.channel} cannot send "
                        f"({type(exc).__name__}: {self.bus_error})", data={"error": self.bus_error},
                        reaction="motion refused; the drives get no new setpoints and hold (their communication "
                                 "watchdog quick-stops them)"))

    def _on_heartbeat(self, axis: Cia402Axis, nmt_state: int) -> None:
        self.watchdog.beat(axis.config.node_id)
        if nmt_state == NMT_OPERATIONAL:
            axis.seen_operational = True
        elif axis.seen_operational and axis.fault_latched is None and not self.closing:  # e.g. a reboot
            self._raise_fault(axis, "NMT_STATE", f"axis '{axis.name}': drive left OPERATIONAL "
                              f"(NMT state {nmt_state})", {"nmt_state": nmt_state}, self.clock.now())

    def _on_heartbeat_lost(self, node_id: int, last_beat: float, now: float) -> None:
        axis = self._by_node[node_id]
        self._raise_fault(axis, "HEARTBEAT_LOST", f"axis '{axis.name}' (node {node_id}): no heartbeat for "
                          f"{1e3 * (now - last_beat):.0f} ms (timeout {1e3 * self.config.heartbeat_timeout:.0f} ms)",
                          {"last_beat": last_beat, "node_id": node_id}, now)

    def _on_emcy(self, axis: Cia402Axis, emcy) -> None:
        now = self.clock.now()
        if emcy.code & 0xFF00 == 0:
            self._log(Event(now, f"drivers.can.{axis.name}", "EMCY_RESET", f"axis '{axis.name}': error reset"))
            return
        name = ds.EMCY_NAMES.get(emcy.code, emcy.get_desc() or "unknown")
        self._raise_fault(axis, "EMCY", f"axis '{axis.name}': EMCY 0x{emcy.code:04X} ({name})",
                          {"emcy_code": emcy.code, "error_register": emcy.register}, now)
