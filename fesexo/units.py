"""Unit conversions used at the edges (files, CLI, device frames); SI everywhere inside."""

from __future__ import annotations

import math

DEG_PER_RAD = 180.0 / math.pi
US_PER_S = 1e6
MA_PER_A = 1e3


def deg_to_rad(angle_deg: float) -> float:
    return angle_deg / DEG_PER_RAD


def rad_to_deg(angle_rad: float) -> float:
    return angle_rad * DEG_PER_RAD


def us_to_s(duration_us: float) -> float:
    return duration_us / US_PER_S


def s_to_us(duration_s: float) -> float:
    return duration_s * US_PER_S


def ma_to_a(current_ma: float) -> float:
    return current_ma / MA_PER_A


def a_to_ma(current_a: float) -> float:
    return current_a * MA_PER_A
