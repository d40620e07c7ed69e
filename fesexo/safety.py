"""The safety supervisor: the one gate between every controller and every device command.

Limits come from the devices, the protocol and the subject's calibration. Any violation or
fault (out-of-range or non-finite request, device error, lost reply, stale or jumping encoder,
joint or velocity limit, too many deadline misses or one as long as the drive's command timeout,
SIGINT/SIGTERM) drives the rig to the safe state — stimulation stopped, zero torque, motor mode
exited — records an event, and raises SafetyStop. Controllers saturate their own outputs; the
supervisor never sends a request it would have to alter, except for soft joint limits, pulse-width
slew limiting and quantization toward zero onto the device's steps (what it checks is what it sends).
"""

from __future__ import annotations

import math
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType

from fesexo.devices import MOTOR_MODELS, STIMULATOR_MODELS
from fesexo.errors import DeviceError, JointZeroError, SafetyStop
from fesexo.hardware.exo_can import JointState
from fesexo.hardware.interfaces import Devices, JointDrive, Stimulator
from fesexo.protocol import Protocol, Safety
from fesexo.signals import SIGNAL_EXIT_CODES, lost_signal

STALE_VELOCITY_RAD_S = 0.05  # a reading that reports this much motion must change
STALE_TORQUE_GAP_NM = 0.2  # ... as must one whose torque is this far from the command
# While the loop only holds the arm beside other work: a period this late trips (half of the AK
# drives' 100 ms command timeout, fesexo.devices.MotorModel.command_timeout_s, after which a drive
# without commands drops its torque)
HOLDING_LATENESS_MAX_S = 0.05


@dataclass(frozen=True)
class SafetyEvent:
    """Something the session file must record: when (rig clock), what kind, details."""

    time_s: float
    kind: str
    detail: str


class Interrupted(SafetyStop):
    """SIGINT or SIGTERM: the rig is in the safe state; exit 130 or 143."""

    def __init__(self, signum: int) -> None:
        name = signal.Signals(signum).name
        super().__init__(f"stopped by {name}: rig is in the safe state", hint="rerun the command to resume")
        self.exit_code = SIGNAL_EXIT_CODES.get(signal.Signals(signum), 1)


class Supervisor:
    """Checks and forwards exo torque and pulse-width commands; trips to the safe state on any fault.

    Stimulation ceilings (docs/method.md §9, docs/devices.md): a pulse width never exceeds the subject's
    calibrated maximum, the protocol's ceiling or the device's maximum, and is 0 or at least the
    device's minimum; a current never exceeds the subject's calibrated current, the protocol's
    ceiling or the device's maximum. Requests are quantized toward zero onto the device's steps
    before they are checked, and the checked value is the one the driver sends.
    """

    def __init__(
        self,
        safety: Safety,
        exo: JointDrive,
        stimulator: Stimulator,
        stimulator_kind: str,
        clock: Callable[[], float],
        period_s: float,
        channels: dict[str, int],
        current_a: dict[str, float],
        pw_max_s: dict[str, float] | None = None,
        subject_current_a: dict[str, float] | None = None,
        drive_command_timeout_s: float = math.inf,
    ) -> None:
        """drive_command_timeout_s: how long the drive keeps its torque without a command (its
        model's, fesexo.devices); a period at least this late trips, the drive having let go."""
        self.safety = safety
        self.drive_command_timeout_s = drive_command_timeout_s
        self.exo = exo
        self.stimulator = stimulator
        self.device = STIMULATOR_MODELS[stimulator_kind]
        self.clock = clock
        self.period_s = period_s
        self.channels = dict(channels)
        self.current_requested_a = dict(current_a)
        self.current_a = {m: self.device.quantize_current_a(a) for m, a in current_a.items()}
        self.set_subject_limits(pw_max_s or {}, subject_current_a or {})
        self.events: list[SafetyEvent] = []
        self.armed = False
        self.tripped = False
        self.pending_signal: int | None = None
        self.deadline_misses = 0
        self._pw_last = dict.fromkeys(channels, 0.0)
        self._last_state: JointState | None = None
        self._last_state_s = 0.0  # rig clock at that reading
        self._last_reply_s = 0.0  # ... and the bus's receive timestamp of its reply
        self._same_count = 0
        self._last_command_nm = 0.0
        self.only_holding = False  # see deadline_missed

    def set_subject_limits(self, pw_max_s: dict[str, float], current_a: dict[str, float]) -> None:
        """The subject's own ceilings (from calibration) beside the protocol's and the device's: each
        muscle's pulse-width and current ceiling is the lowest of the three, on the device's steps."""
        pw_ceiling = min(self.safety.pulse_width_max_s, self.device.pulse_width_max_s)
        current_ceiling = min(self.safety.current_max_a, self.device.current_max_a)
        self.pw_max_s = {
            m: self.device.quantize_pulse_width_s(min(pw_ceiling, pw_max_s.get(m, pw_ceiling)))
            for m in self.channels
        }
        self.current_max_a = {
            m: self.device.quantize_current_a(min(current_ceiling, current_a.get(m, current_ceiling)))
            for m in self.channels
        }

    # ------------------------------------------------------------------ events
    def record(self, kind: str, detail: str) -> None:
        self.events.append(SafetyEvent(self.clock(), kind, detail))

    def trip(self, kind: str, detail: str) -> SafetyStop:
        """Safe state now, the event recorded; returns the SafetyStop for the caller to raise."""
        self.record(kind, detail)
        self.safe_state()
        if kind == "signal" and self.pending_signal is not None:
            return Interrupted(self.pending_signal)
        return SafetyStop(
            f"safety stop ({kind}): {detail}", hint="check the subject and the rig, then re-arm"
        )

    def safe_state(self) -> None:
        """Stimulation off, zero torque, motor released. Each step is tried; failures are recorded."""
        self.tripped = True
        self.armed = False
        try:
            self.stimulator.stop()
        except DeviceError as exc:
            self.record("safe-state", f"stimulator stop failed: {exc}")
        try:
            self.exo.disable()
        except DeviceError as exc:
            self.record("safe-state", f"motor release failed: {exc}")
        self._pw_last = dict.fromkeys(self.channels, 0.0)

    # ------------------------------------------------------------------ arming
    def arm(self, frequency_hz: float) -> JointState:
        """Check limits, configure the stimulator, enable the exo; refuse outside the joint limits."""
        for muscle, current in self.current_a.items():
            ceiling = self.current_max_a[muscle]
            if not (math.isfinite(current) and 0.0 < current <= ceiling + 1e-12):
                raise self.trip(
                    "current-limit",
                    f"{muscle} current {self.current_requested_a[muscle] * 1e3:g} mA "
                    f"({current * 1e3:g} mA on the {self.device.name}'s steps) is outside "
                    f"0–{ceiling * 1e3:g} mA",
                )
        try:
            self.stimulator.configure(self.channels, self.current_a, frequency_hz)
            state = self.exo.enable()
        except JointZeroError as exc:  # refused: safe state, and the operator is told how to zero
            self.trip("joint-zero", str(exc))
            raise
        except DeviceError as exc:
            raise self.trip("device", str(exc)) from exc
        if not self.safety.joint_min_rad <= state.theta_rad <= self.safety.joint_max_rad:
            raise self.trip(
                "joint-limit",
                f"refusing to enable at {math.degrees(state.theta_rad):.1f}°, outside the joint limits",
            )
        self.armed, self.tripped = True, False
        self._last_state, self._last_state_s, self._same_count = state, self.clock(), 0
        self._last_reply_s = self.exo.last_reply_s
        self.deadline_misses = 0
        self.record("armed", f"at {math.degrees(state.theta_rad):.1f}°")
        return state

    def release(self) -> None:
        """Normal end: stimulation off, torque zero, motor mode exited."""
        if self.armed:
            self.safe_state()
            self.tripped = False
            self.record("released", "normal end")

    # ------------------------------------------------------------------ commands
    def _check_signal(self) -> None:
        if self.pending_signal is not None:
            raise self.trip("signal", signal.Signals(self.pending_signal).name)

    def command_torque(self, tau_exo_nm: float) -> JointState:
        """Send one exo torque through the limits; returns the checked joint state."""
        self._check_signal()
        if not self.armed:
            raise SafetyStop("rig is not armed", hint="arm the rig before commanding it")
        limit = self.safety.exo_torque_max_nm
        if not math.isfinite(tau_exo_nm):
            raise self.trip("nan", f"controller returned exo torque {tau_exo_nm}")
        if abs(tau_exo_nm) > limit + 1e-9:
            raise self.trip("torque-limit", f"exo torque {tau_exo_nm:.2f} N·m requested, limit {limit:g} N·m")
        tau = tau_exo_nm + self._soft_limit_torque()
        tau = min(max(tau, -limit), limit)
        self._last_command_nm = tau
        try:
            state = self.exo.command_torque(tau)
        except DeviceError as exc:
            raise self.trip("device", str(exc)) from exc
        self._check_state(state)
        return state

    def _soft_limit_torque(self) -> float:
        st = self._last_state
        if st is None:
            return 0.0
        s = self.safety
        if st.theta_rad < s.soft_min_rad:
            return s.soft_limit_stiffness_nm_per_rad * (
                s.soft_min_rad - st.theta_rad
            ) - s.soft_limit_damping_nms * min(st.theta_dot_rad_s, 0.0)
        if st.theta_rad > s.soft_max_rad:
            return -s.soft_limit_stiffness_nm_per_rad * (
                st.theta_rad - s.soft_max_rad
            ) - s.soft_limit_damping_nms * max(st.theta_dot_rad_s, 0.0)
        return 0.0

    def _check_state(self, state: JointState) -> None:
        s = self.safety
        if not (math.isfinite(state.theta_rad) and math.isfinite(state.theta_dot_rad_s)):
            raise self.trip("encoder", "non-finite joint state")
        if not s.joint_min_rad <= state.theta_rad <= s.joint_max_rad:
            raise self.trip("joint-limit", f"elbow at {math.degrees(state.theta_rad):.1f}°")
        if abs(state.theta_dot_rad_s) > s.velocity_max_rad_s:
            raise self.trip("velocity-limit", f"elbow moving at {math.degrees(state.theta_dot_rad_s):.0f}°/s")
        last, now, reply_s = self._last_state, self.clock(), self.exo.last_reply_s
        if last is not None:
            # The joint moves with the rig's clock: a late period on the wall clock allows more motion.
            # The time between the two replies counts too: a host stalled after one reply arrived,
            # before it read the clock, would otherwise measure too short a span for the motion.
            elapsed_s = max(self.period_s, now - self._last_state_s, reply_s - self._last_reply_s)
            if abs(state.theta_rad - last.theta_rad) > 3.0 * s.velocity_max_rad_s * elapsed_s:
                raise self.trip(
                    "encoder-jump",
                    f"angle jumped {math.degrees(state.theta_rad - last.theta_rad):.1f}° "
                    f"in {elapsed_s * 1e3:.1f} ms",
                )
            # A joint at rest can repeat its reading exactly; a frozen one repeats it while it reports
            # motion or while the commanded torque moves away from the torque it reports.
            if (
                state.theta_rad == last.theta_rad
                and state.theta_dot_rad_s == last.theta_dot_rad_s
                and state.tau_exo_nm == last.tau_exo_nm
            ):
                self._same_count += 1
                if self._same_count > s.encoder_stale_periods and (
                    abs(state.theta_dot_rad_s) >= STALE_VELOCITY_RAD_S
                    or abs(self._last_command_nm - state.tau_exo_nm) >= STALE_TORQUE_GAP_NM
                ):
                    raise self.trip("stale-encoder", f"joint state frozen for {self._same_count} periods")
            else:
                self._same_count = 0
        self._last_state, self._last_state_s, self._last_reply_s = state, now, reply_s

    def set_pulse_widths(self, pw_s: dict[str, float]) -> dict[str, float]:
        """Send per-muscle pulse widths within the limits (slew-limited); returns what was sent."""
        self._ready_to_stimulate()
        sent = {}
        step = self.safety.pw_slew_max_s
        for muscle in self.channels:
            pw = self._checked_pulse_width(muscle, pw_s.get(muscle, 0.0))
            last = self._pw_last[muscle]
            slewed = self.device.quantize_pulse_width_s(min(max(pw, last - step), last + step))
            # stepping down into the device's dead band (0 < pw < min) turns the muscle off instead:
            # turning stimulation off is never slew-limited
            sent[muscle] = slewed if self.device.pulse_width_allowed(slewed) else 0.0
        self._send_pulse_widths(sent)
        return sent

    def _checked_pulse_width(self, muscle: str, pw: float) -> float:
        """The request on the device's steps, or a trip if it is outside the envelope."""
        if not math.isfinite(pw) or pw < 0.0:
            raise self.trip("nan", f"{muscle} pulse width {pw} requested")
        q = self.device.quantize_pulse_width_s(pw)
        if not self.device.pulse_width_allowed(q):
            raise self.trip(
                "pw-limit",
                f"{muscle} pulse width {pw * 1e6:.1f} µs requested: the {self.device.name} delivers 0 or "
                f"{self.device.pulse_width_min_s * 1e6:g}–{self.device.pulse_width_max_s * 1e6:g} µs",
            )
        if q > self.pw_max_s[muscle] + 1e-12:
            raise self.trip(
                "pw-limit",
                f"{muscle} pulse width {pw * 1e6:.0f} µs requested, "
                f"limit {self.pw_max_s[muscle] * 1e6:.0f} µs",
            )
        return q

    def stimulation_off(self) -> None:
        """Every pulse width to zero at once: stopping is not slew-limited (a fault stops at once too),
        so nothing stimulates after this, whatever the last pulse widths were."""
        self._ready_to_stimulate()
        self._send_pulse_widths(dict.fromkeys(self.channels, 0.0))

    def _ready_to_stimulate(self) -> None:
        self._check_signal()
        if not self.armed:
            raise SafetyStop("rig is not armed", hint="arm the rig before stimulating")

    def _send_pulse_widths(self, sent: dict[str, float]) -> None:
        try:
            self.stimulator.set_pulse_widths(sent)
        except DeviceError as exc:
            raise self.trip("stimulator", str(exc)) from exc
        self._pw_last = sent

    def single_pulse(self, muscle: str, pw_s: float) -> None:
        """One pulse on one muscle's channel, within the same pulse-width limits."""
        self._ready_to_stimulate()
        pw = self._checked_pulse_width(muscle, pw_s)
        try:
            self.stimulator.single_pulse(muscle, pw)
        except DeviceError as exc:
            raise self.trip("stimulator", str(exc)) from exc

    def keep_alive(self) -> None:
        self._check_signal()
        try:
            self.stimulator.keep_alive()
        except DeviceError as exc:
            raise self.trip("stimulator", str(exc)) from exc

    def reset_deadline_budget(self) -> None:
        """Start counting deadline misses afresh: the budget covers one trial, or the moves and
        holds between two trials, never both (a noisy stretch must not carry into the next)."""
        self.deadline_misses = 0

    def deadline_missed(self, late_s: float) -> None:
        """A period ended ``late_s`` past its deadline. One at least the drive's command timeout late
        trips at once: the drive went that long without a command and dropped its torque, so the arm
        fell unsupported (a measurement or trial would go on with it spoiled); else it counts against
        the budget."""
        if late_s >= self.drive_command_timeout_s:
            raise self.trip(
                "deadline",
                f"a period {late_s * 1e3:.0f} ms late: the drive went longer than its "
                f"{self.drive_command_timeout_s * 1e3:.0f} ms command timeout without a command and "
                "dropped its torque",
            )
        if self.only_holding:
            # holding the arm beside the workflow's work (ArmedRig.held): no measurement to spoil;
            # what matters is that the drive hears from the loop well within its command timeout
            if late_s > HOLDING_LATENESS_MAX_S:
                raise self.trip("deadline", f"a holding period {late_s * 1e3:.0f} ms late")
            return
        self.deadline_misses += 1
        if self.deadline_misses > self.safety.deadline_miss_budget:
            raise self.trip(
                "deadline", f"{self.deadline_misses} deadline misses (last {late_s * 1e3:.1f} ms late)"
            )

    @contextmanager
    def signals(self) -> Iterator[None]:
        """While inside, SIGINT/SIGTERM make the next command trip to the safe state. Only the main
        thread receives signals: in another (a Dask worker's task) the process's owner handles them."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, _frame: FrameType | None) -> None:
            self.pending_signal = signum

        previous = {sig: signal.signal(sig, handler) for sig in SIGNAL_EXIT_CODES}
        if self.pending_signal is None:  # one received before, whose exception was lost
            self.pending_signal = lost_signal()
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)


def supervise(
    protocol: Protocol,
    devices: Devices,
    current_a: dict[str, float] | None = None,
    pw_max_s: dict[str, float] | None = None,
    subject_current_a: dict[str, float] | None = None,
) -> Supervisor:
    """The supervisor for a protocol's rig, with its channels, currents and loop period; the subject's
    calibrated ceilings (pulse width and current per muscle) once calibration has found them."""
    st = protocol.rig.stimulator
    return Supervisor(
        protocol.safety,
        devices.exo,
        devices.stimulator,
        st.kind,
        devices.clock,
        protocol.control.loop_period_s,
        st.channels,
        st.current_a if current_a is None else current_a,
        pw_max_s,
        subject_current_a,
        MOTOR_MODELS[protocol.rig.exo.motor_model].command_timeout_s,
    )
