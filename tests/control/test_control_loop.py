"""The whole control layer in closed loop with simulated stages, a bending needle and the simulated
tracker: a full insertion, a tracking loss with search and reacquisition, and adversarial MPCs."""
from __future__ import annotations


import numpy as np
import pytest

from needle.types import StageCommand, TipObservation

from needle.control.config import ControlConfig, SupervisorConfig, TrajectoryConfig
from needle.control.controller import ControlLoop
from needle.control.mpc import AXES, MPCResult, NeedleProbeMPC
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig
from needle.control.supervisor import MOVING_AXES, Mode, Trigger

CYCLE = 1.0 / 240.0
PLAN_EVERY = 8  # 30 Hz frames and MPC steps


def make_config():
    base = ControlConfig()
    d, entry = np.asarray(base.needle.direction), np.asarray(base.needle.entry_point)
    target = entry + 0.025 * d
    return ControlConfig(trajectory=TrajectoryConfig(cycle=CYCLE),
                         supervisor=SupervisorConfig(target=tuple(target), hold_time=None))


class Bench:
    """Plant + tracker + control loop, stepped together."""

    def __init__(self, Plant, config, seed=0, hide=None, tracker=None):
        self.config = config
        self.plant = Plant(config)
        self.plant.axes["probe_x"].reset(0.01)
        self.plant.axes["probe_y"].reset(0.002)
        self.plant.axes["probe_z"].reset(0.003)
        self.loop = ControlLoop(config)
        self.loop.set_homed(True)
        self.tracker = SimulatedTracker(tracker or SimulatedTrackerConfig(latency=0.03, dropout_probability=0.05),
                                        self.plant.imaging, seed)
        self.hide = hide  # (t0, t1): the tracker loses the tip (e.g. shadowing)
        self.in_flight: list[TipObservation] = []
        self.k = 0
        self.log = []       # (t, mode, needle depth, true tip, commands)
        self.plans = []

    def run(self, seconds, until=None):
        for _ in range(int(round(seconds / CYCLE))):
            t = self.k * CYCLE
            for sample in self.plant.encoder_samples():
                self.loop.add_encoder(sample)
            if self.k % PLAN_EVERY == 0:
                self.loop.add_frame(t)
                obs = self.tracker.observe(t, self.plant.true_tip(), self.plant.probe_pose(), self.k).observation
                if self.hide and self.hide[0] <= t < self.hide[1]:
                    obs = TipObservation(obs.t_acquired, obs.box, 0.02, obs.latency, obs.frame_index)
                self.in_flight.append(obs)
            for obs in [o for o in self.in_flight if o.t_arrival <= t + 1e-12]:
                self.in_flight.remove(obs)
                self.loop.add_observation(obs, now=t)
            if self.k % PLAN_EVERY == 0:
                self.plans.append(self.loop.plan(t))
            commands = self.loop.cycle(t + CYCLE)
            for c in commands:
                self.plant.axes[c.axis].command(c.position, c.velocity)
            self.log.append((t, self.loop.mode, self.plant.axes["needle"].position, self.plant.true_tip(), commands))
            self.plant.step(CYCLE)
            self.k += 1
            if until is not None and until(self):
                return

    def remaining_true(self):
        sup = self.loop.supervisor
        return sup.needle.along_path_distance(self.plant.true_tip(), sup.target)


def mode_changes(loop):
    return [(e.data["from"], e.data["to"]) for e in loop.events if e.code == "MODE_CHANGE"]


def test_full_insertion_reaches_the_target_without_overshoot(plant_cls):
    bench = Bench(plant_cls, make_config(), seed=1)
    bench.loop.request(Trigger.START)
    bench.run(20.0, until=lambda b: b.loop.mode is Mode.TARGET_REACHED)
    assert bench.loop.mode is Mode.TARGET_REACHED, mode_changes(bench.loop)
    assert mode_changes(bench.loop) == [("IDLE", "HOMING"), ("HOMING", "APPROACH"), ("APPROACH", "INSERT"),
                                        ("INSERT", "TARGET_REACHED")]
    assert not [e for e in bench.loop.events if e.severity.value == "fault"]
    # the true tip (which bends away from the kinematic model) is at the target along the path
    sup = bench.loop.supervisor
    progress = [sup.needle.along_path_distance(tip, sup.target) for _, _, _, tip, _ in bench.log]
    assert abs(bench.remaining_true()) < 0.5e-3
    assert min(progress) > -0.5e-3  # never more than the estimation error past the target
    # the probe kept the tip in the imaging plane and centred laterally
    lateral, elevation, _ = bench.plant.imaging.plane_offsets(bench.plant.true_tip(), bench.plant.probe_pose())
    assert abs(elevation) < bench.config.probe.slice_thickness / 2 and abs(lateral) < 1e-3
    last = bench.plans[-1]
    # and the last plan saw the target on the insertion line through the estimated tip (within the
    # lateral drift that bevel bending leaves here, ~1.4 mm: a 1-DOF needle stage cannot steer it back)
    assert last.lateral_miss < 2e-3, last.lateral_miss
    # then retract back to the entry point
    bench.loop.request(Trigger.RETRACT)
    bench.run(15.0, until=lambda b: b.loop.mode is Mode.IDLE)
    assert bench.loop.mode is Mode.IDLE and bench.plant.axes["needle"].position < 1e-3


def test_tracking_loss_searches_holds_the_needle_and_resumes(plant_cls):
    config = make_config()
    bench = Bench(plant_cls, config, seed=2)
    bench.loop.request(Trigger.START)
    bench.run(20.0, until=lambda b: b.loop.mode is Mode.INSERT)
    t_insert = bench.k * CYCLE
    bench.hide = (t_insert + 2.0, t_insert + 4.0)
    bench.run(25.0, until=lambda b: b.loop.mode is Mode.TARGET_REACHED)
    changes = mode_changes(bench.loop)
    assert ("INSERT", "TRACKING_LOST") in changes and ("TRACKING_LOST", "SEARCH") in changes
    assert ("SEARCH", "INSERT") in changes and changes[-1] == ("INSERT", "TARGET_REACHED")
    # while searching, the needle stood still and the probe swept in elevation
    searching = [(depth, cmds) for _, mode, depth, _, cmds in bench.log if mode is Mode.SEARCH]
    depths = np.array([d for d, _ in searching])
    assert depths.max() - depths.min() < 1e-5
    probe_y = np.array([c[2].position for _, c in searching])
    assert probe_y.max() - probe_y.min() > config.probe.slice_thickness / 2
    # and the loss happened in the middle of the insertion, not because it ended
    lost_at = next(e.t for e in bench.loop.events if e.code == "MODE_CHANGE" and e.data["to"] == "TRACKING_LOST")
    assert lost_at - bench.hide[0] <= config.supervisor.lost_timeout + 0.3
    assert abs(bench.remaining_true()) < 0.5e-3


class AdversarialMPC(NeedleProbeMPC):
    """Claims success and returns whatever `style` makes of the honest plan."""

    def __init__(self, config, style, seed=0):
        super().__init__(config)
        self.style, self.rng = style, np.random.default_rng(seed)

    def solve(self, t, problem):
        honest = super().solve(t, problem)
        ref = dict(honest.reference)
        r = ref["needle"]
        if self.style == "wild":
            ref = {a: StageCommand(r.t, a, *self.rng.uniform(-0.2, 0.2, 3)) for a in AXES}
        elif self.style == "speeding":  # 20 % over the insertion speed
            v = self.config.supervisor.insertion_speed_range[1] * 1.2
            ref["needle"] = StageCommand(r.t, "needle", problem.position[0] + v * self.cfg.dt, v, 0.0)
        elif self.style == "deep":      # aim past the insertion depth limit
            ref["needle"] = StageCommand(r.t, "needle", self.config.limits.insertion_depth_limit + 1e-3, 0.0, 0.0)
        elif self.style == "nan":
            ref["probe_y"] = StageCommand(r.t, "probe_y", float("nan"))
        return MPCResult(True, ref, honest.positions, honest.velocities, honest.accelerations, honest.solve_time,
                         "adversarial", 0.0)


@pytest.mark.parametrize("style", ["wild", "speeding", "deep", "nan"])
def test_safety_stops_an_adversarial_mpc(plant_cls, style):
    config = make_config()
    bench = Bench(plant_cls, config, seed=3)
    bench.loop.request(Trigger.START)
    bench.run(20.0, until=lambda b: b.loop.mode is Mode.INSERT)
    bench.run(1.0)
    bench.loop.mpc = AdversarialMPC(config, style)
    start = len(bench.log)
    bench.run(2.0)
    faults = [e for e in bench.loop.events if e.severity.value == "fault"]
    assert faults and all(f.reaction == "quick_stop" for f in faults)
    assert bench.loop.mode is Mode.QUICK_STOP
    # every command that reached the drives respected the limits, and the stages came to rest
    prev = {c.axis: c for c in bench.log[start - 1][4]}
    for _, mode, _, _, commands in bench.log[start:]:
        for c in commands:
            lim = config.limits.axis(c.axis)
            hi = min(lim.position_max, config.limits.insertion_depth_limit) if c.axis == "needle" else lim.position_max
            assert lim.position_min - 1e-7 <= c.position <= hi + 1e-7
            assert abs(c.velocity) <= lim.max_velocity * 1.001
            assert abs(c.velocity - prev[c.axis].velocity) <= lim.max_acceleration * 1.001 * CYCLE + 1e-7
            if c.axis == "needle":
                assert c.velocity <= config.supervisor.insertion_speed_range[1] * 1.001
            if c.axis not in MOVING_AXES.get(mode, ()):
                assert abs(c.velocity) <= abs(prev[c.axis].velocity) + 1e-9
            prev[c.axis] = c
    assert all(abs(c.velocity) < 1e-9 for c in bench.log[-1][4])


def test_setpoints_restart_where_homing_left_the_stages(plant_cls):
    config = make_config()
    bench = Bench(plant_cls, config, seed=4)
    bench.loop.set_homed(False)
    bench.loop.request(Trigger.START)
    bench.run(0.2)
    assert bench.loop.mode is Mode.HOMING
    # the drives home on their own: the stages move without our setpoints
    for name, position in (("needle", 0.004), ("probe_x", -0.01), ("probe_y", 0.0015)):
        bench.plant.axes[name].reset(position)
    bench.loop.set_homed(True)
    start = len(bench.log)
    bench.run(20.0, until=lambda b: b.loop.mode is Mode.INSERT)
    assert bench.loop.mode is Mode.INSERT
    assert not [e for e in bench.loop.events if e.severity.value == "fault"]
    first = {c.axis: c for c in bench.log[start + 8][4]}  # the first setpoints after homing
    assert abs(first["probe_x"].position + 0.01) < 1e-3 and abs(first["needle"].position - 0.004) < 1e-6
