"""The controller interface: what a trial's controller is given and what it returns.

A condition of the protocol names a controller; the runner builds one per trial from a
``TrialSetup`` and, every loop period, hands it a ``Sample`` and applies what ``command`` returns:
the exo torque now, and the FES torque the muscles should give (allocated onto biceps and triceps
and sent at the FES updates, ``sample.fes_tick``). Everything passes the supervisor's limits.
A lab's controller implements this class and registers it under the ``fesexo.controllers`` entry
point group (docs/controllers.md).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from fesexo.dynamics import MuscleDynamics, PlantParams
from fesexo.protocol import Condition, Control

FLAG_SOLVER_FAILED = 1
FLAG_FES_SATURATED = 2
FLAG_SOLVER_BUSY = 4  # a planning tick skipped because the previous solve had not finished


@dataclass(frozen=True)
class Reference:
    """The trial's reference at every loop sample (SI), and what the muscles can give along it."""

    t_s: np.ndarray
    theta_d_rad: np.ndarray
    theta_dot_d_rad_s: np.ndarray
    r_biceps_nm: np.ndarray  # calibrated maximum FES torque at θ_d (flexion, ≥ 0)
    r_triceps_nm: np.ndarray  # ... (extension, ≤ 0)


class TrialLog(Protocol):
    """Where a controller notes what the trial file should keep about its computation."""

    def solve(self, k: int, latency_s: float, host_solve_s: float, success: bool) -> None:
        """A plan asked for at sample k took effect ``latency_s`` later (the host computed it in
        ``host_solve_s``), and failed if not success."""

    def skipped(self, k: int) -> None:
        """The planning tick at sample k was skipped (the previous solve was still running)."""

    def cost_shift(self, k: int, shift: float) -> None:
        """From sample k the MPC's input cost has shifted this far (0 … 1) toward the exo."""

    def fes_estimate(self, k: int, delivered_nm: float, gain_biceps: float, gain_triceps: float) -> None:
        """At sample k the controller estimates this FES torque delivered and these gains on R(θ)."""


@dataclass(frozen=True)
class TrialSetup:
    """What a controller is given once, before its trial."""

    condition: Condition
    control: Control  # the protocol's [control] settings (loop and FES periods, pd, mpc, ...)
    plant: PlantParams  # the calibrated model of this subject in the exo
    reference: Reference
    exo_torque_max_nm: float  # the supervisor clips to this anyway
    paced: bool  # wall clock (a real rig) or lockstep (the simulated rig as fast as it goes)
    log: TrialLog
    seed: int = 0  # this trial's own seed (from the subject and the schedule slot), for any draws
    # each muscle's calibrated response to stimulation (transport delay, twitch time-to-peak)
    muscles: Mapping[str, MuscleDynamics] = field(default_factory=dict)
    # each muscle's FES gain (biceps, triceps) the session's last complete trial of this condition
    # ended with, for a controller that estimates it (None: the first such trial, or none recorded)
    carried_fes_gain: tuple[float, float] | None = None

    @property
    def params(self) -> Mapping[str, Any]:
        """The condition's own parameters (``[conditions.NAME.params]``)."""
        return self.condition.params


class Sample(NamedTuple):
    """One loop sample, as the controller sees it (SI); a new one every period (a named tuple: it is
    built 1000 times a second, five times faster than a frozen dataclass)."""

    k: int  # index into the reference arrays
    theta_rad: float
    theta_dot_rad_s: float
    r_biceps_nm: float  # what each muscle can give at the measured angle (calibrated map)
    r_triceps_nm: float
    fes_tick: bool  # the FES demand returned now is allocated and sent to the stimulator
    tau_exo_nm: float = 0.0  # the exo torque the drive reports (what the last command delivered)
    alpha_biceps: float = 0.0  # the activations being stimulated (allocated at the last FES update)
    alpha_triceps: float = 0.0


class Controller(ABC):
    """One trial's controller. ``command`` is called once every loop period, inside the 1 kHz loop:
    it must return within a fraction of a period and never do I/O; slow planning goes elsewhere
    (the built-in MPC solves in a worker process on a real rig)."""

    def __init__(self, setup: TrialSetup) -> None:
        self.setup = setup

    @classmethod
    def check_params(cls, params: Mapping[str, Any]) -> None:
        """Raise ValueError saying what is wrong with a condition's ``params`` (checked before a
        session starts, so a bad value never reaches a trial). Default: no parameters."""
        if params:
            raise ValueError(f"takes no parameters (given: {', '.join(sorted(params))})")

    @abstractmethod
    def command(self, sample: Sample) -> tuple[float, float]:
        """(exo torque N·m, FES torque demand N·m) for this sample; the demand is ignored in a
        condition without FES."""

    def fes_gain(self) -> tuple[float, float]:
        """The gains (biceps, triceps) by which the allocation scales the calibrated R(θ) at each FES
        update: a controller that estimates what FES delivers returns its estimate. Default: 1, 1."""
        return 1.0, 1.0

    def wait_ready(self, hold: Callable[[], None]) -> None:  # noqa: B027 - optional hook
        """Before the trial: return once ready, calling ``hold`` (holds the arm ~50 ms) meanwhile."""

    def after_command(self, k: int) -> None:  # noqa: B027 - optional hook
        """After sample k's torque is out: work that may use the rest of the period."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """After the trial, also a stopped one: release what the controller holds."""


ControllerFactory = Callable[[TrialSetup], Controller]
