"""`fesexo rig check|serve`: exercise the rig's devices once; keep a simulated rig up for other tools."""

from __future__ import annotations

import gc
import math
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from fesexo.cli.operator import RichOperator
from fesexo.cli.ui import (
    CanChannelOpt,
    CanInterfaceOpt,
    CtrlC,
    StimulatorPortOpt,
    console,
    guarded,
    raise_if_signalled,
)
from fesexo.devices import STIMULATOR_MODELS
from fesexo.hardware.connect import Wiring
from fesexo.hardware.exo_can import bus_config
from fesexo.hardware.sim.motor_node import LateReply, SimulatedMotorNode
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.loop import REALTIME_PRIORITY, freeze_interpreter, one_maths_thread, realtime_scheduling
from fesexo.protocol import load_protocol
from fesexo.signals import SIGNALS_RECEIVED, lost_signal
from fesexo.workflow.rig import connected_rig
from fesexo.workflow.zeroing import take_zero

SERVED_RIG_PRIORITY = REALTIME_PRIORITY - 10  # below the host's loop: the host's deadlines come first
DEFAULT_GROUP = "239.74.163.2"  # python-can's udp_multicast default IPv4 group (UdpMulticastBus)
app = typer.Typer(help="Check the rig the protocol names, or serve the simulated rig.", no_args_is_help=True)

ProtocolOpt = Annotated[
    Path | None, typer.Option("--protocol", help="Protocol TOML (default: the built-in study).")
]
SubjectOpt = Annotated[str, typer.Option("--subject", help="Virtual subject id (simulated rig only).")]


@app.command("check")
@guarded
def check(
    protocol_file: ProtocolOpt = None,
    subject: SubjectOpt = "S01",
    realtime: Annotated[
        bool, typer.Option("--realtime", help="Run the simulated rig on the wall clock.")
    ] = False,
    yes: Annotated[
        bool, typer.Option("--yes", "-y", help="The arm is at the reference posture: do not ask.")
    ] = False,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    stimulator_port: StimulatorPortOpt = None,
) -> None:
    """Zero the joint at the reference posture (for this check only), connect, enable, hold the
    current angle for 1 s, one brief low stimulus per channel, release."""
    protocol = load_protocol(protocol_file)
    wiring = Wiring(can_interface, can_channel, stimulator_port)
    with connected_rig(protocol, subject, realtime, wiring=wiring) as (sim, devices, sup):
        st = protocol.rig.stimulator
        paced = sim is None or realtime
        with sup.signals():
            # a zero for this check only, at the reference posture (a session keeps its own)
            zero, _spread = take_zero(protocol, devices, sim, RichOperator(yes))
            devices.exo.zero = zero
            state = sup.arm(protocol.stimulation.frequency_hz)
            hold_rad = state.theta_rad
            gains = protocol.control.pd
            limit = protocol.safety.exo_torque_max_nm
            period = protocol.control.loop_period_s
            pulses: dict[str, str] = {}
            muscles = list(st.channels)
            pw_low = STIMULATOR_MODELS[st.kind].pulse_width_min_s
            pulse_at = {round((i + 1) * 0.25 / period): m for i, m in enumerate(muscles)}
            next_tick = time.perf_counter()
            peak_err = 0.0
            for k in range(round(1.0 / period)):
                tau = gains.kp * (hold_rad - state.theta_rad) - gains.kd * state.theta_dot_rad_s
                state = sup.command_torque(min(max(tau, -limit), limit))
                peak_err = max(peak_err, abs(state.theta_rad - hold_rad))
                if k in pulse_at:
                    muscle = pulse_at[k]
                    sup.single_pulse(muscle, pw_low)
                    pulses[muscle] = (
                        f"single pulse {pw_low * 1e6:.0f} µs at {st.current_a[muscle] * 1e3:.0f} mA: "
                        "acknowledged"
                    )
                elif k % 100 == 0:
                    sup.keep_alive()
                if paced:
                    next_tick += period
                    time.sleep(max(0.0, next_tick - time.perf_counter()))
            sup.release()
    table = Table(title="rig check", header_style="bold")
    table.add_column("device")
    table.add_column("reported")
    table.add_row(
        "rig",
        f"{protocol.rig.kind}" + (f" (virtual subject {subject})" if protocol.rig.kind == "sim" else ""),
    )
    table.add_row(
        "exo drive",
        f"{protocol.rig.exo.motor_model} id {protocol.rig.exo.motor_id}: held "
        f"{math.degrees(hold_rad):.1f}° for 1 s (peak error {math.degrees(peak_err):.2f}°), "
        f"{state.temperature_c} °C, fault {state.fault.name.lower()}",
    )
    for muscle in muscles:
        table.add_row(f"stimulator ch {st.channels[muscle]} ({muscle})", pulses.get(muscle, "no pulse sent"))
    table.add_row("released", "stimulation stopped, torque zero, motor mode exited")
    console.print(table)


@app.command("list")
@guarded
def list_devices() -> None:
    """Show the CAN interfaces python-can detects and the serial ports pyserial lists, with the
    protocol keys that choose them and what to fix first (a USB serial latency timer above 1 ms)."""
    from fesexo.hardware import discover  # python-can's backend probing is only wanted here

    channels, ports = discover.can_channels(), discover.serial_ports()
    can_table = Table(title="CAN interfaces (python-can)", header_style="bold")
    for column in ("interface", "channel", "set in the protocol"):
        can_table.add_column(column)
    for c in channels:
        can_table.add_row(c.interface, c.channel, escape(c.protocol_keys))
    console.print(can_table)
    if not channels:
        console.print(
            "no CAN adapter found: plug one in; on Linux bring a SocketCAN one up with "
            "[bold]sudo ip link set can0 up type can bitrate 1000000[/]"
        )
    port_table = Table(title="serial ports (pyserial)", header_style="bold")
    for column in ("port", "description", "hardware id", "set in the protocol", "check"):
        port_table.add_column(column)
    for p in ports:
        check = f"latency timer {p.latency_timer_ms} ms: lower it" if p.latency_fix else "ok"
        port_table.add_row(p.device, p.description, p.hwid, escape(p.protocol_keys), check)
    console.print(port_table)
    for p in ports:
        if p.latency_fix:
            console.print(f"{p.device}: {escape(p.latency_fix)}", soft_wrap=True)
    if not ports:
        console.print("no serial port found: plug in the stimulator's USB serial adapter")
    console.print(escape('then set [rig] kind = "hardware" and run fesexo rig check --protocol FILE'))


@app.command("serve")
@guarded
def serve(
    protocol_file: ProtocolOpt = None,
    subject: SubjectOpt = "S01",
    can_group: Annotated[
        str,
        typer.Option(
            "--can-channel",
            help="The udp_multicast group the drive is put on: GROUP or GROUP:PORT (IPv4 multicast).",
        ),
    ] = DEFAULT_GROUP,
    power_up_offset_deg: Annotated[
        float | None,
        typer.Option(
            "--power-up-offset-deg",
            help="The drive's position at the joint's 0 as it powered up (default: drawn for the subject).",
        ),
    ] = None,
) -> None:
    """Run the simulated rig in this process, on the wall clock, as a rig other processes connect to
    through the hardware path: its drive on python-can's udp_multicast, its stimulator on a pty.
    While the drive is released the simulated operator holds the arm at the reference posture (for
    zeroing). Ctrl-C stops it cleanly."""
    protocol = load_protocol(protocol_file)
    offset_rad = None if power_up_offset_deg is None else math.radians(power_up_offset_deg)
    # its threads (the drive's frames, the body's clock, the stimulator) inherit this thread's
    # scheduling: under SCHED_FIFO where allowed, below a host loop's priority, as a device's firmware
    with (
        realtime_scheduling(SERVED_RIG_PRIORITY) as scheduling,
        one_maths_thread(),  # no BLAS thread spinning beside the host's loop
        SimulatedRig(
            protocol,
            subject,
            clock="realtime",
            power_up_offset_rad=offset_rad,
            shared_can=can_group,
            hold_released_at_reference=True,
        ) as rig,
    ):
        # what start-up built is kept out of every collection before a host connects: a full pass
        # over it stalls the drive's replies for 0.1–0.3 s, longer than a host waits for one
        freeze_interpreter()
        info, exo = rig.describe(), protocol.rig.exo
        # the viewer at the lowest priority: at normal priority, on two cores without SCHED_FIFO, a
        # viewer's receiving competes with this rig and its host, and it stopped most wall-clock trials
        bus = bus_config(info["can_interface"], info["can_channel"])
        viewer_args = f"-i {bus['interface']} -c {bus['channel']}" + (
            f" --bus-kwargs port={bus['port']}" if "port" in bus else ""
        )
        console.print(
            f"simulated rig up: subject {info['subject']}, stimulator [bold]{info['stimulator']}[/] "
            f"({protocol.rig.stimulator.kind}, {protocol.rig.stimulator.baudrate} baud), CAN "
            f"[bold]{info['can_interface']} {info['can_channel']}[/] (motor id {exo.motor_id}, "
            f"{exo.motor_model})",
            soft_wrap=True,
        )
        console.print(
            escape(
                f'connect with [rig] kind = "hardware", [rig.exo] interface = "{info["can_interface"]}", '
                f'channel = "{info["can_channel"]}", [rig.stimulator] port = "{info["stimulator"]}" '
                f"(or --can-interface, --can-channel, --stimulator-port on calibrate, run and rig check); "
                f"watch the wire with: nice -n 19 python -m can.viewer {viewer_args}"
            ),
            soft_wrap=True,
        )
        console.print(
            f"the rig's threads run under {scheduling}; {gc.get_freeze_count()} objects of its start-up "
            "kept out of garbage collection; press Ctrl-C to stop",
            soft_wrap=True,
        )
        console.file.flush()  # tools reading this through a pipe need the port path now
        late = 0
        try:
            while lost_signal() is None:  # a Ctrl-C whose exception a library swallowed still stops it
                time.sleep(0.2)
                late += _report_late_replies(rig.motor)
            raise_if_signalled()
        except (CtrlC, KeyboardInterrupt):
            SIGNALS_RECEIVED.clear()  # acted on: how a served rig is stopped, not a failure
            late += _report_late_replies(rig.motor)
            console.print(f"stopped ({late} late {'reply' if late == 1 else 'replies'} while served)")


def late_replies_line(replies: list[LateReply], budget_s: float) -> str:
    """One line for the served drive's replies that left after a host stops waiting: the host
    running the rig did not schedule it in time, which a host's 'no reply' stop then means."""
    n, longest_ms = len(replies), max(r.latency_s for r in replies) * 1e3
    which = "a reply" if n == 1 else f"{n} replies"
    return (
        f"late: the simulated drive sent {which} more than {budget_s * 1e3:.0f} ms (the protocol's "
        f"can_reply_timeout_s) after the frame arrived, the longest {longest_ms:.1f} ms: this host did "
        "not run the served rig in time (a host waiting on it stops with 'no reply'): serve it under "
        "SCHED_FIFO (as root) on CPUs it need not share with other work"
    )


def _report_late_replies(motor: SimulatedMotorNode) -> int:
    """Print what the drive's thread has recorded since the last call; how many there were."""
    replies: list[LateReply] = []
    while motor.late_replies:
        replies.append(motor.late_replies.popleft())
    if replies and motor.reply_budget_s is not None:
        console.print(escape(late_replies_line(replies, motor.reply_budget_s)), soft_wrap=True)
        console.file.flush()  # a tool reading this through a pipe sees it as it happens
    return len(replies)
