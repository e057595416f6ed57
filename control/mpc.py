"""Model-predictive control of the needle axis and the three probe axes (casadi QP).

Model: every axis is a triple integrator (position, velocity, acceleration; the decision is the
jerk), discretised exactly at the MPC step (the frame period). Planning with the jerk limit makes
every plan one that ruckig can follow (a plan with acceleration steps cannot be tracked by a
jerk-limited generator, and re-planning from where ruckig actually is then diverges). The tip is predicted along the horizon as the current tip
estimate moved by the planned insertion along the path (the kinematic offset held), so the needle's
objective is the along-path distance to the target and the probe objectives are linear in the
decisions: the whole problem is one QP, built and compiled once.

Objectives: insert to the target depth (along-path distance -> 0) without overshoot (a soft
one-sided constraint with an exact L1 penalty, including a conservative braking margin at the end
of the horizon), keep the tip in the imaging plane (probe elevation = tip elevation + search
offset), near the image centre laterally (probe lateral = tip lateral + search offset), and the probe
face at the contact depth; smooth accelerations.
Constraints: position limits (with a linear braking margin), velocity, acceleration and jerk
limits for every axis (hard); the mode's needle speed bounds, widened along the horizon by what full
braking needs, soft with an exact L1 penalty (with the jerk limit, a needle still accelerating
when a mode stops it cannot meet a bound exactly at the next samples, and the QP must stay
feasible). The lateral miss (distance from
the target to the insertion line) cannot be controlled by insertion and is only reported.

Every solve is checked: the solver's own success flag, finite values, and our own evaluation of
the constraints at the returned point with a tight tolerance. On failure the controller falls back
to braking every axis to rest.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Optional

import casadi as ca
import numpy as np

from needle.errors import ConfigError
from needle.events import Event, Severity

from needle.control.config import ControlConfig
from needle.control.kinematics import NeedleModel, brake
from needle.types import AXES, StageCommand

SOURCE = "control.mpc"
NEEDLE, PX, PY, PZ = range(4)

_SOLVER_OPTIONS = {
    "osqp": lambda tol, it: {"osqp": {"eps_abs": tol, "eps_rel": tol, "max_iter": it, "polish": True,
                                      "verbose": False}, "warm_start_primal": True,
                             "warm_start_dual": True},
    "qrqp": lambda tol, it: {"print_iter": False, "print_header": False, "print_info": False,
                             "max_iter": it, "constr_viol_tol": tol, "dual_inf_tol": tol},
    "qpoases": lambda tol, it: {"printLevel": "none", "nWSR": it, "terminationTolerance": tol},
    "daqp": lambda tol, it: {"daqp": {"primal_tol": tol, "dual_tol": tol, "iter_limit": it}},
    "proxqp": lambda tol, it: {"proxqp": {"eps_abs": tol, "max_iter": it}},
    "highs": lambda tol, it: {"highs": {"primal_feasibility_tolerance": tol, "dual_feasibility_tolerance": tol,
                                        "output_flag": False}},
}


@dataclass(frozen=True)
class MPCProblem:
    """Everything that changes from one solve to the next."""

    position: np.ndarray          # (4,) axis positions now (the setpoint state the plan starts from)
    velocity: np.ndarray          # (4,)
    acceleration: np.ndarray      # (4,) last commanded acceleration (for smoothness)
    tip: np.ndarray               # (3,) estimated tip in W
    target_depth: float           # needle depth at which the tip reaches the target along the path
    overshoot_sign: float         # +1: never beyond target_depth; -1: never short of it (retract)
    needle_speed_bounds: tuple[float, float]
    probe_offsets: np.ndarray     # (N, 2) lateral, elevation offsets of the probe from the predicted tip
    contact_z: float              # probe face depth in W
    # the probe holds where the plan starts instead of following the tip (a stuck-tip check,
    # control/supervisor.py: the needle withdraws under a probe that stands still), in elevation at
    # probe_hold_elevation (W, m) where that is given
    probe_holds: bool = False
    probe_hold_elevation: Optional[float] = None


@dataclass(frozen=True)
class MPCResult:
    success: bool
    reference: dict               # axis -> StageCommand one MPC step ahead (position, velocity, acceleration)
    positions: np.ndarray         # (N, 4) planned positions
    velocities: np.ndarray        # (N, 4)
    accelerations: np.ndarray     # (N, 4)
    solve_time: float             # s (wall clock)
    status: str
    max_violation: float


class NeedleProbeMPC:
    def __init__(self, config: ControlConfig, on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.cfg = config.mpc
        self.on_event = on_event
        self.needle = NeedleModel.from_config(config.needle)
        self.home = np.asarray(config.probe.home, float)
        limits = [config.limits.axis(a) for a in AXES]
        self.pmin = np.array([lim.position_min for lim in limits])
        self.pmax = np.array([lim.position_max for lim in limits])
        self.pmax[NEEDLE] = min(self.pmax[NEEDLE], config.limits.insertion_depth_limit)
        self.vmax = np.array([config.planned_max_velocity(a) for a in AXES])   # less the drives' allowance
        self.amax = np.array([lim.max_acceleration for lim in limits])
        self.jmax = np.array([lim.max_jerk for lim in limits])
        self.horizon = self.cfg.horizon
        self._build()
        self._warm: Optional[dict] = None

    # ------------------------------------------------------------ building
    def _build(self) -> None:
        N, dt, w = self.horizon, self.cfg.dt, self.cfg.weights
        d = self.needle.direction
        u = ca.SX.sym("u", N, 4)                 # jerks
        # one slack each (L-infinity exact penalties): overshoot, needle below / above the mode's
        # speed bounds; few variables keep the QP small and fast
        over, lo_s, hi_s = ca.SX.sym("over"), ca.SX.sym("lo_s"), ca.SX.sym("hi_s")
        x = ca.vertcat(ca.vec(u), over, lo_s, hi_s)
        n_par = 4 + 4 + 4 + 3 + 1 + 1 + 2 * N + 2 * N + 1 + 1 + 1
        par = ca.SX.sym("par", n_par)
        p0, v0, a_prev, tip = par[0:4], par[4:8], par[8:12], par[12:15]
        s_target, sign = par[15], par[16]
        v_lo, v_hi = par[17:17 + N], par[17 + N:17 + 2 * N]
        offsets = ca.reshape(par[17 + 2 * N:17 + 4 * N], N, 2)
        z_contact = par[17 + 4 * N]
        hold, hold_y = par[18 + 4 * N], par[19 + 4 * N]

        cost = 0
        g, lbg, ubg = [], [], []
        pos, vel, acc = p0.T, v0.T, a_prev.T     # row vectors (1 x 4)
        positions, velocities, accelerations = [], [], []
        # stopping distance <= v^2 / (2 a) + v a / j (the jerk ramp); the chord over [0, vmax] is linear
        braking = self.vmax / (2.0 * self.amax) + self.amax / self.jmax
        for k in range(N):
            jerk = u[k, :]
            pos = pos + vel * dt + acc * dt ** 2 / 2.0 + jerk * dt ** 3 / 6.0
            vel = vel + acc * dt + jerk * dt ** 2 / 2.0
            acc = acc + jerk * dt
            positions.append(pos)
            velocities.append(vel)
            accelerations.append(acc)
            s = pos[NEEDLE]
            tip_k = tip + (s - p0[NEEDLE]) * d
            probe_w = pos[1:4].T + self.home
            # where the probe should be: over the predicted tip (plus the offsets), or where it starts
            aim_x = (1 - hold) * (tip_k[0] + offsets[k, 0]) + hold * (p0[1] + self.home[0])
            aim_y = (1 - hold) * (tip_k[1] + offsets[k, 1]) + hold * hold_y
            cost += w.depth * (s - s_target) ** 2
            cost += w.lateral * (probe_w[0] - aim_x) ** 2
            cost += w.elevation * (probe_w[1] - aim_y) ** 2
            cost += w.contact * (probe_w[2] - z_contact) ** 2
            cost += w.acceleration * ca.sumsqr(acc) + w.jerk * ca.sumsqr(jerk)
            # hard: position limits with a braking margin, velocity and acceleration limits
            for j in range(4):
                # p + c v inside the limits, with p inside them, is p + c max(v, 0) <= max and
                # p + c min(v, 0) >= min: room to brake in the direction of motion
                g += [pos[j], pos[j] + braking[j] * vel[j], vel[j], acc[j]]
                lbg += [self.pmin[j], self.pmin[j], -self.vmax[j], -self.amax[j]]
                ubg += [self.pmax[j], self.pmax[j], self.vmax[j], self.amax[j]]
            # soft: no overshoot, and the mode's needle speed bounds (widened along the horizon by
            # what full braking needs; the slack only covers what the jerk limit adds to that)
            g += [sign * (s - s_target) - over, vel[NEEDLE] - v_lo[k] + lo_s, vel[NEEDLE] - v_hi[k] - hi_s]
            lbg += [-ca.inf, 0.0, -ca.inf]
            ubg += [0.0, ca.inf, 0.0]
        # the plan must end able to stop before the target (conservative linear braking margin)
        g += [sign * (pos[NEEDLE] + sign * braking[NEEDLE] * vel[NEEDLE] - s_target) - over]
        lbg += [-ca.inf]
        ubg += [0.0]
        cost += w.overshoot * over ** 2 + w.overshoot_linear * over
        cost += w.speed_bound * (lo_s ** 2 + hi_s ** 2) + w.speed_bound_linear * (lo_s + hi_s)

        g = ca.vertcat(*g)
        self._lbg, self._ubg = np.array(lbg, float), np.array(ubg, float)
        n_u = 4 * N
        self._lbx = np.concatenate([np.repeat(-self.jmax, N), np.zeros(3)])
        self._ubx = np.concatenate([np.repeat(self.jmax, N), np.full(3, np.inf)])
        self._n_u, self._n_x, self._n_g = n_u, x.shape[0], g.shape[0]
        opts = dict(_SOLVER_OPTIONS.get(self.cfg.solver, lambda tol, it: {})(self.cfg.tolerance,
                                                                             self.cfg.max_iterations))
        opts["error_on_fail"] = False  # we check success ourselves every cycle and fall back
        if not ca.has_conic(self.cfg.solver):
            raise ConfigError(f"mpc.solver: casadi has no '{self.cfg.solver}' QP plugin in this installation")
        self._solver = ca.qpsol("needle_probe_mpc", self.cfg.solver, {"x": x, "p": par, "f": cost, "g": g}, opts)
        self._trajectory = ca.Function("trajectory", [x, par],
                                       [ca.vertcat(*positions), ca.vertcat(*velocities), ca.vertcat(*accelerations), g])

    # -------------------------------------------------------------- solving
    def parameters(self, problem: MPCProblem) -> np.ndarray:
        offsets = np.asarray(problem.probe_offsets, float).reshape(self.horizon, 2)
        lo, hi = problem.needle_speed_bounds
        v0, slack = float(problem.velocity[NEEDLE]), self.amax[NEEDLE] * self.cfg.dt * np.arange(1, self.horizon + 1)
        v_lo = np.minimum(lo, v0 + slack)   # a needle faster than allowed must only brake at full rate
        v_hi = np.maximum(hi, v0 - slack)
        hold_y = problem.position[2] + self.home[1] if problem.probe_hold_elevation is None else problem.probe_hold_elevation
        return np.concatenate([problem.position, problem.velocity, problem.acceleration, problem.tip,
                               [problem.target_depth, problem.overshoot_sign], v_lo, v_hi,
                               offsets.T.reshape(-1), [problem.contact_z, float(problem.probe_holds), hold_y]]).astype(float)

    def solve(self, t: float, problem: MPCProblem) -> MPCResult:
        par = self.parameters(problem)
        args = dict(p=par, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        if self._warm is not None:
            args.update(self._warm)
        start = time.perf_counter()
        try:
            sol = self._solver(**args)
            stats = self._solver.stats()
            ok, status = bool(stats.get("success", False)), str(stats.get("return_status", ""))
        except RuntimeError as exc:  # a plugin that raises despite error_on_fail=False
            sol, ok, status = None, False, f"exception: {exc}"
        elapsed = time.perf_counter() - start
        violation = float("inf")
        if sol is not None:
            xs = np.asarray(sol["x"]).ravel()
            positions, velocities, accelerations, g = (np.asarray(m) for m in self._trajectory(xs, par))
            g = g.ravel()
            violation = max(float(np.max(np.maximum(self._lbg - g, 0.0), initial=0.0)),
                            float(np.max(np.maximum(g - self._ubg, 0.0), initial=0.0)),
                            float(np.max(np.maximum(self._lbx - xs, 0.0), initial=0.0)),
                            float(np.max(np.maximum(xs - self._ubx, 0.0), initial=0.0)))
            if not np.all(np.isfinite(xs)):
                ok, status = False, status + " (non-finite solution)"
            elif violation > self.cfg.constraint_tolerance:
                ok, status = False, status + f" (constraint violation {violation:.2e})"
        if not ok:
            self._warm = None
            self._emit(Event(t, SOURCE, "MPC_FAILED", f"QP not solved ({status}): braking to rest",
                             Severity.WARNING, {"status": status}))
            return self.fallback(t, problem, elapsed, status, violation)
        u = xs[:self._n_u].reshape(4, self.horizon).T
        # warm start: the plan shifted by one step, and the duals as they were
        shifted = np.concatenate([u[1:], np.zeros((1, 4))]).T.reshape(-1)
        self._warm = {"x0": np.concatenate([shifted, xs[self._n_u:]]), "lam_x0": np.asarray(sol["lam_x"]).ravel(),
                      "lam_g0": np.asarray(sol["lam_g"]).ravel()}
        ref = {a: StageCommand(t + self.cfg.dt, a, float(positions[0, i]), float(velocities[0, i]),
                               float(accelerations[0, i])) for i, a in enumerate(AXES)}
        return MPCResult(True, ref, positions, velocities, accelerations, elapsed, status, violation)

    def fallback(self, t: float, problem: MPCProblem, elapsed: float = 0.0, status: str = "fallback",
                 violation: float = float("nan")) -> MPCResult:
        """Brake every axis to rest at full deceleration (the safe reference when no plan exists)."""
        dt, N = self.cfg.dt, self.horizon
        positions, velocities, accelerations = np.zeros((N, 4)), np.zeros((N, 4)), np.zeros((N, 4))
        p, v = np.array(problem.position, float), np.array(problem.velocity, float)
        for k in range(N):
            for i in range(4):
                p[i], v[i], accelerations[k, i] = brake(p[i], v[i], self.amax[i], dt)
            p = np.clip(p, self.pmin, self.pmax)
            positions[k], velocities[k] = p, v
        ref = {a: StageCommand(t + dt, a, float(positions[0, i]), float(velocities[0, i]), float(accelerations[0, i]))
               for i, a in enumerate(AXES)}
        return MPCResult(False, ref, positions, velocities, accelerations, elapsed, status, violation)

    def reset_warm_start(self) -> None:
        self._warm = None

    def wrap_solver(self, wrap: Callable[[Any], Any]) -> None:
        """Replace the QP solver with `wrap(solver)`: something called like the casadi solver (keyword
        arguments in, a solution dict out; `stats()`) that can stand between every solve and the
        solver, e.g. a fault injection that makes it fail. A RuntimeError it raises is a failed solve."""
        self._solver = wrap(self._solver)

    def _emit(self, event: Event) -> None:
        if self.on_event is not None:
            self.on_event(event)
