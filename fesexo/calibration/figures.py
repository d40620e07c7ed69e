"""Calibration plots saved beside the session file (PNG), one per step (matplotlib's object API: no
backend is chosen, so importing this changes nothing for a notebook)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.recruitment import SequenceAnalysis
from fesexo.calibration.torque_map import TorqueMap

# Fixed margins (figure fractions) that fit these plots' labels, ticks and titles at their sizes: a
# layout engine would measure them all in a pass of its own before the drawing, a third of the time
# the three figures take in a calibration.
SINGLE = {"left": 0.12, "right": 0.97, "bottom": 0.12, "top": 0.92}
SIDE_BY_SIDE = {"left": 0.06, "right": 0.985, "bottom": 0.12, "top": 0.92, "wspace": 0.18}


def gravity_figure(path: Path, theta_rad: np.ndarray, tau_nm: np.ndarray, model: GravityModel) -> Path:
    fig = Figure(figsize=(6, 4))
    fig.subplots_adjust(**SINGLE)
    ax = fig.subplots()
    grid = np.linspace(theta_rad.min() - 0.1, theta_rad.max() + 0.1, 200)
    ax.plot(np.degrees(theta_rad), tau_nm, "o", label="holds")
    ax.plot(
        np.degrees(grid),
        model.predict(grid),
        "-",
        label=f"M = {model.gravity_gain_nm:.2f} N·m, θ_rest = {np.degrees(model.theta_rest_rad):.1f}°, "
        f"R² = {model.r2:.4f}",
    )
    ax.set(xlabel="elbow angle (deg)", ylabel="holding torque (N·m)", title="Gravity model")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return path


def recruitment_figure(path: Path, analyses: dict[str, SequenceAnalysis]) -> Path:
    fig = Figure(figsize=(5 * len(analyses), 4))
    fig.subplots_adjust(**SIDE_BY_SIDE)
    axes = fig.subplots(1, len(analyses), squeeze=False)
    for ax, (muscle, a) in zip(axes[0], analyses.items(), strict=True):
        c = a.curve
        grid = np.linspace(c.pw_min_s, c.pw_max_s, 200)
        scale = c.full_torque_nm()
        ax.plot(a.ramp_pw_s * 1e6, a.ramp_raw_nm / scale, ".", ms=1, alpha=0.3, label="raw ramp torque")
        ax.plot(a.ramp_pw_s * 1e6, a.ramp_static_nm / scale, ".", ms=1, alpha=0.3, label="deconvolved")
        ax.plot(
            grid * 1e6, c.predict(grid), "k-", label=f"sigmoid fit (T_p = {c.time_to_peak_s * 1e3:.0f} ms)"
        )
        ax.set(xlabel="pulse width (µs)", ylabel="activation", title=muscle, ylim=(-0.1, 1.2))
        # upper left: the activation is near zero at short pulse widths, so that corner is empty
        # ("best" would test each of the ramps' 64 000 points against each spot: 0.2 s a figure)
        ax.legend(fontsize=8, markerscale=8, loc="upper left")
    fig.savefig(path, dpi=110)
    return path


def torque_map_figure(path: Path, maps: dict[str, TorqueMap]) -> Path:
    fig = Figure(figsize=(6, 4))
    fig.subplots_adjust(**SINGLE)
    ax = fig.subplots()
    grid = np.radians(np.linspace(-70, 25, 200))
    for muscle, m in maps.items():
        mean, std = m.predict(grid, return_std=True)
        (line,) = ax.plot(np.degrees(grid), mean, label=muscle)
        ax.fill_between(
            np.degrees(grid), mean - 1.96 * std, mean + 1.96 * std, color=line.get_color(), alpha=0.2
        )
        ax.plot(np.degrees(m.theta_rad), m.max_torque_nm, "o", color=line.get_color(), ms=3)
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set(
        xlabel="elbow angle (deg)", ylabel="max torque (N·m)", title="Max-torque map R(θ) (GPR, 95 % band)"
    )
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return path
