"""Position hold for calibration: a PID with anti-windup and a minimum-jerk reference. Pure."""

from __future__ import annotations

from dataclasses import dataclass


def minimum_jerk(t_s: float, duration_s: float, start: float, end: float) -> float:
    """Position along a rest-to-rest minimum-jerk move at time t (held at both ends)."""
    if duration_s <= 0.0 or t_s >= duration_s:
        return end
    if t_s <= 0.0:
        return start
    tau = t_s / duration_s
    return start + (end - start) * tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


@dataclass
class PositionHold:
    """τ = K_p e + K_i ∫e − K_d θ̇, saturated at ±limit (integration stops while saturated)."""

    kp: float
    ki: float
    kd: float
    limit_nm: float
    integral: float = 0.0

    def torque(self, theta_ref_rad: float, theta_rad: float, theta_dot_rad_s: float, dt_s: float) -> float:
        error = theta_ref_rad - theta_rad
        raw = self.kp * error + self.ki * (self.integral + error * dt_s) - self.kd * theta_dot_rad_s
        if -self.limit_nm < raw < self.limit_nm:
            self.integral += error * dt_s
        return min(max(raw, -self.limit_nm), self.limit_nm)
