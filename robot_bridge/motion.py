"""Joint-space motion: velocity/acceleration limiting and trajectory playback.

Every joint command of every robot passes ``MotionLimiter.step``, so no source (a recorded
trajectory, the live teleoperation stream, the stop-to-rest motion) can exceed the limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_bridge import kinematics as kin


@dataclass(frozen=True)
class MotionLimits:
    """Per-command limits; the default velocity is a fraction of NAO's motor maxima."""

    max_velocity_rad_s: float = 3.5
    max_acceleration_rad_s2: float = 30.0

    def velocity_rad_s(self) -> np.ndarray:
        return np.minimum(kin.MAX_VELOCITY_RAD_S, self.max_velocity_rad_s)


class MotionLimiter:
    """Tracks a target joint vector without exceeding velocity/acceleration limits.

    The target's own velocity is fed forward, so a moving target within limits is followed
    without lag; the remaining error is closed as fast as the limits allow while still being
    able to brake (``v ≤ sqrt(2 a |e|)``), so the joint does not overshoot.
    """

    def __init__(self, positions_rad: np.ndarray, *, limits: MotionLimits | None = None) -> None:
        self.limits = limits or MotionLimits()
        self.positions_rad = np.array(positions_rad, dtype=np.float64)
        self.velocities_rad_s = np.zeros_like(self.positions_rad)
        self._v_max = self.limits.velocity_rad_s()
        self._a_max = self.limits.max_acceleration_rad_s2
        self.saturated = False  # last step hit a limit

    def reset(self, positions_rad: np.ndarray) -> None:
        self.positions_rad = np.array(positions_rad, dtype=np.float64)
        self.velocities_rad_s = np.zeros_like(self.positions_rad)

    def step(
        self,
        target_rad: np.ndarray,
        *,
        dt_s: float,
        target_velocity_rad_s: np.ndarray | None = None,
    ) -> np.ndarray:
        target = np.clip(np.asarray(target_rad, dtype=np.float64), kin.LOWER_RAD, kin.UPPER_RAD)
        ff = (
            np.zeros_like(target)
            if target_velocity_rad_s is None
            else np.asarray(target_velocity_rad_s, dtype=np.float64)
        )
        err = target - self.positions_rad
        mag = np.abs(err)
        # Discrete-time braking speed: the fastest speed from which k whole steps of a·dt
        # deceleration (plus one partial step) stop exactly on the target; the continuous
        # sqrt(2 a |e|) overshoots by up to a step and then jerks.
        a_dt = self._a_max * dt_s
        k = np.floor((np.sqrt(1.0 + 8.0 * mag / (a_dt * dt_s)) - 1.0) / 2.0)
        rem = mag - a_dt * dt_s * k * (k + 1) / 2.0
        v_brake = k * a_dt + rem / ((k + 1) * dt_s)
        closing = np.sign(err) * v_brake
        v_des = np.clip(ff + closing, -self._v_max, self._v_max)
        dv = np.clip(v_des - self.velocities_rad_s, -self._a_max * dt_s, self._a_max * dt_s)
        self.saturated = bool(
            (np.abs(ff + closing) > self._v_max + 1e-9).any()
            or (np.abs(v_des - self.velocities_rad_s) > self._a_max * dt_s + 1e-9).any()
        )
        v = self.velocities_rad_s + dv
        new = np.clip(self.positions_rad + v * dt_s, kin.LOWER_RAD, kin.UPPER_RAD)
        self.velocities_rad_s = (new - self.positions_rad) / dt_s
        self.positions_rad = new
        return new.copy()


@dataclass
class JointTrajectory:
    """Joint positions ``(n, N_JOINTS)`` sampled at ``rate_hz``, starting at ``start_s``."""

    positions_rad: np.ndarray
    rate_hz: float
    start_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return max(len(self.positions_rad) - 1, 0) / self.rate_hz

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Linearly interpolated position and velocity at absolute time ``t_s`` (held at ends)."""
        n = len(self.positions_rad)
        if n == 1:
            return self.positions_rad[0].copy(), np.zeros(self.positions_rad.shape[1])
        x = (t_s - self.start_s) * self.rate_hz
        if x <= 0:
            return self.positions_rad[0].copy(), np.zeros(self.positions_rad.shape[1])
        if x >= n - 1:
            return self.positions_rad[-1].copy(), np.zeros(self.positions_rad.shape[1])
        i = int(x)
        f = x - i
        a, b = self.positions_rad[i], self.positions_rad[i + 1]
        return a + f * (b - a), (b - a) * self.rate_hz


def lead_in_s(
    from_rad: np.ndarray, to_rad: np.ndarray, *, limits: MotionLimits, speed_fraction: float = 0.5
) -> float:
    """Time to move between two poses at a fraction of the velocity limit (plus a ramp)."""
    dist = np.abs(np.asarray(to_rad) - np.asarray(from_rad))
    v = limits.velocity_rad_s() * speed_fraction
    t = float(np.max(dist / v)) if len(dist) else 0.0
    return t + (limits.max_velocity_rad_s * speed_fraction) / limits.max_acceleration_rad_s2
