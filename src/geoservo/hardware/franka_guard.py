"""The Franka loop's per-cycle parts: its timer and its guard (:mod:`geoservo.hardware.franka_loop`).

- :class:`CallbackTimer`: the step and the period of every cycle in preallocated ring buffers,
  the overruns of the budgets, the robot cycles missed (from libfranka's ``Duration``);
- :class:`CycleGuard`: the verdicts that end the motion (a non-finite torque, a joint, the end
  effector or a guarded point too fast, a point leaving the workspace within a look-ahead, a
  joint in its limit margin), from the robot's own kinematics (libfranka's ``zero_jacobian``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from geoservo._types import FloatArray
from geoservo.hardware.franka import N_JOINTS

if TYPE_CHECKING:
    from geoservo.hardware.franka_loop import LoopSettings, Sample

#: libfranka's control period, s.
PERIOD_S = 1e-3


# ----- timing ---------------------------------------------------------------------------


def _stats(values: FloatArray) -> dict[str, float | None]:
    if values.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(values.max()), "mean": float(values.mean())}


class CallbackTimer:
    """Step and period of every cycle, in ms, in preallocated ring buffers (no allocation per cycle)."""

    def __init__(self, capacity: int, step_budget_ms: float, period_budget_ms: float) -> None:
        self.step_ms = np.zeros(capacity)
        self.period_ms = np.zeros(capacity)
        self.capacity = capacity
        self.step_budget_ms = step_budget_ms
        self.period_budget_ms = period_budget_ms
        self.cycles = 0
        self.periods = 0
        self.step_overruns = 0
        self.period_overruns = 0
        self.missed_robot_cycles = 0
        self.step_max_ms = 0.0
        self.period_max_ms = 0.0

    def record(self, step_ms: float, period_ms: float | None, duration_s: float) -> None:
        i = self.cycles % self.capacity
        self.step_ms[i] = step_ms
        self.cycles += 1
        if step_ms > self.step_budget_ms:
            self.step_overruns += 1
        if step_ms > self.step_max_ms:
            self.step_max_ms = step_ms
        if period_ms is not None:
            self.period_ms[self.periods % self.capacity] = period_ms
            self.periods += 1
            if period_ms > self.period_budget_ms:
                self.period_overruns += 1
            if period_ms > self.period_max_ms:
                self.period_max_ms = period_ms
        if duration_s > 1.5 * PERIOD_S:
            self.missed_robot_cycles += round(duration_s / PERIOD_S) - 1

    def steps(self) -> FloatArray:
        return self.step_ms[: min(self.cycles, self.capacity)].copy()

    def period_values(self) -> FloatArray:
        return self.period_ms[: min(self.periods, self.capacity)].copy()

    def summary(self) -> dict[str, Any]:
        """p50 / p99 / max / mean of step and period (ms, over the last ``capacity`` cycles;
        the maxima over the whole run), the overrun counts and the budgets."""
        step, period = _stats(self.steps()), _stats(self.period_values())
        if self.cycles:
            step["max"] = self.step_max_ms
        if self.periods:
            period["max"] = self.period_max_ms
        return {
            "cycles": self.cycles,
            "step_ms": step,
            "period_ms": period,
            "step_budget_ms": self.step_budget_ms,
            "period_budget_ms": self.period_budget_ms,
            "step_overruns": self.step_overruns,
            "period_overruns": self.period_overruns,
            "missed_robot_cycles": self.missed_robot_cycles,
        }


# ----- the per-cycle guard --------------------------------------------------------------


class CycleGuard:
    """The verdicts of one cycle: speeds, workspace, joint margins, a finite torque.

    The end effector's twist is libfranka's: ``zero_jacobian(state) dq`` (the robot's own
    model), so the guard needs no model of geoservo's. It runs every cycle: the checks are
    written for a few microseconds (a handful of numpy calls, the 3-vectors in plain floats);
    the message is built only when one trips.

    Args:
        settings: the limits.
        model: libfranka's ``Model`` (``None``: no Cartesian speed or workspace look-ahead).
    """

    def __init__(self, settings: LoopSettings, model: Any = None) -> None:
        self.s = settings
        self.model = model
        self.lower = np.asarray(settings.joint_lower) + settings.joint_margin
        self.upper = np.asarray(settings.joint_upper) - settings.joint_margin
        self.points = [
            tuple(float(c) for c in p) for p in np.asarray(settings.points_flange, float).reshape(-1, 3)
        ]
        self._EE_T_F: FloatArray | None = None
        ws = settings.workspace
        self._box: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...] | None, float] | None = None
        if ws is not None:
            center = None if ws.reach_center is None else tuple(float(c) for c in ws.reach_center)
            self._box = (
                tuple(map(float, ws.lower)),
                tuple(map(float, ws.upper)),
                center,
                float(ws.reach_radius),
            )
        self._cartesian = model is not None and (
            self._box is not None
            or settings.linear_speed_limit is not None
            or settings.angular_speed_limit is not None
        )

    def _outside(self, p: tuple[float, float, float]) -> float:
        """How far (m) point ``p`` is outside the box plus the reach sphere (0 inside)."""
        assert self._box is not None
        lo, hi, c, r = self._box
        d2 = 0.0
        for k in range(3):
            e = lo[k] - p[k] if p[k] < lo[k] else (p[k] - hi[k] if p[k] > hi[k] else 0.0)
            d2 += e * e
        d = math.sqrt(d2)
        if c is not None:
            d += max(math.sqrt((p[0] - c[0]) ** 2 + (p[1] - c[1]) ** 2 + (p[2] - c[2]) ** 2) - r, 0.0)
        return d

    def check(self, sample: Sample, tau: FloatArray) -> str:
        """The reason to end the motion ("" when none)."""
        s = self.s
        if tau.shape != (N_JOINTS,) or not math.isfinite(float(tau.sum())):
            return f"the controller returned a non-finite or malformed torque {np.round(tau, 3).tolist()}"
        q, dq = sample.q, sample.dq
        if s.joint_speed_limit is not None and float(np.abs(dq).max()) > s.joint_speed_limit:
            i = int(np.argmax(np.abs(dq)))
            return f"joint {i + 1} at {dq[i]:.3f} rad/s, limit {s.joint_speed_limit:.3f} rad/s"
        if (q < self.lower).any() or (q > self.upper).any():
            towards = ((q < self.lower) & (dq < 0)) | ((q > self.upper) & (dq > 0))
            if towards.any():
                i = int(np.argmax(towards))
                return (
                    f"joint {i + 1} at {q[i]:.4f} rad moves into its limit margin "
                    f"[{self.lower[i]:.4f}, {self.upper[i]:.4f}] (safety.joint_margin)"
                )
        if not self._cartesian:
            return ""
        return self._cartesian_check(sample)

    def _cartesian_check(self, sample: Sample) -> str:
        s = self.s
        # zero_jacobian is column-major 6 x 7: as a (7, 6) array its rows are J's columns
        Jt = np.array(self.model.zero_jacobian(sample.state)).reshape(N_JOINTS, 6)
        vx, vy, vz, wx, wy, wz = (sample.dq @ Jt).tolist()
        w2 = wx * wx + wy * wy + wz * wz
        if s.angular_speed_limit is not None and w2 > s.angular_speed_limit**2:
            return (
                f"the end effector turns at {math.sqrt(w2):.3f} rad/s, "
                f"limit {s.angular_speed_limit:.3f} rad/s"
            )
        T = sample.O_T_EE
        if self._EE_T_F is None:
            self._EE_T_F = np.linalg.inv(np.asarray(sample.state.F_T_EE, float).reshape(4, 4, order="F"))
        (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = (T @ self._EE_T_F).tolist()
        ex, ey, ez = float(T[0, 3]), float(T[1, 3]), float(T[2, 3])
        look = s.lookahead_s
        lin2 = None if s.linear_speed_limit is None else s.linear_speed_limit**2
        points = [
            (
                r00 * a + r01 * b + r02 * c + tx,
                r10 * a + r11 * b + r12 * c + ty,
                r20 * a + r21 * b + r22 * c + tz,
            )
            for a, b, c in self.points
        ]
        points.append((ex, ey, ez))  # the end effector
        for i, (px, py, pz) in enumerate(points):
            dx, dy, dz = px - ex, py - ey, pz - ez  # the point's velocity: v + w x (p - p_ee)
            ux, uy, uz = vx + wy * dz - wz * dy, vy + wz * dx - wx * dz, vz + wx * dy - wy * dx
            sp2 = ux * ux + uy * uy + uz * uz
            if lin2 is not None and sp2 > lin2:
                assert s.linear_speed_limit is not None
                return (
                    f"a guarded point (#{i}) moves at {math.sqrt(sp2):.3f} m/s, "
                    f"limit {s.linear_speed_limit:.3f} m/s"
                )
            if self._box is not None and self._outside((px + look * ux, py + look * uy, pz + look * uz)) > 0:
                return (
                    f"a guarded point (#{i}, at {[round(px, 3), round(py, 3), round(pz, 3)]} m) would leave "
                    f"the workspace within {look:.2f} s (safety.workspace_lower / workspace_upper)"
                )
        return ""


__all__ = ["PERIOD_S", "CallbackTimer", "CycleGuard"]
