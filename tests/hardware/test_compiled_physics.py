"""The virtual subject's compiled physics (fesexo.hardware.sim.physics) computes exactly what its
Python source computes: the same body, driven by the same inputs, once compiled and once interpreted
(NUMBA_DISABLE_JIT), ends every period in the same state, bit for bit."""

from __future__ import annotations

import json
import os
import subprocess
import sys

# every effect of the body, each alone and all together, with and without end stops, noise, fatigue
TRACE = r"""
import json, math, sys
import numpy as np
from fesexo.dynamics import JointStops
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.subject import virtual_subject
from fesexo.protocol.schema import BODY_EFFECTS

cases = [(), *[(e,) for e in BODY_EFFECTS if e != "stimulator_latency"], tuple(BODY_EFFECTS)]
rows = []
for i, effects in enumerate(cases):
    body_effects = tuple(e for e in effects if e != "stimulator_latency")
    subject = virtual_subject(f"S{40 + i}", 2026, body_effects)
    stops = JointStops(math.radians(-70.0), math.radians(25.0)) if i % 2 else None
    body = Body(subject, stops=stops, torque_limit_nm=18.0, effects=body_effects, noise=i % 3 != 2,
                fatigue=i % 4 != 3)
    body.start_trial(i)
    rng = np.random.default_rng(i)
    for k in range(1200):
        if k % 150 == 0:
            tau = float(rng.uniform(-8.0, 8.0))
            pw = [float(rng.uniform(0.0, 60e-6)) if rng.uniform() < 0.7 else 0.0 for _ in range(2)]
        if k == 600:
            body.rest(5.0)
        if k == 900:
            body.place(0.4)
        body.step(tau + 0.5 * math.sin(k / 40.0), pw[0], pw[1], 0.06, 0.055)
        reading = body.sense()
        rows.append([body.theta_rad, body.theta_dot_rad_s, body.link_theta_rad, body.link_theta_dot_rad_s,
                     body.encoder_theta_rad, body.drive_velocity_rad_s(), body.gap_rad, *reading,
                     body.fes_torque_nm(), *[m.torque_scale for m in body.muscles.values()],
                     *[m.activation for m in body.muscles.values()]])
print(json.dumps([[x.hex() for x in row] for row in rows]))
"""


def _trace(compiled: bool) -> list[list[str]]:
    env = dict(os.environ)
    env.pop("NUMBA_DISABLE_JIT", None)
    if not compiled:
        env["NUMBA_DISABLE_JIT"] = "1"
    out = subprocess.run([sys.executable, "-c", TRACE], env=env, capture_output=True, text=True, check=True)
    trace: list[list[str]] = json.loads(out.stdout)
    return trace


def test_the_compiled_body_ends_every_period_exactly_where_its_python_source_does() -> None:
    compiled, interpreted = _trace(compiled=True), _trace(compiled=False)
    assert len(compiled) == len(interpreted) == 7 * 1200
    for period, (a, b) in enumerate(zip(compiled, interpreted, strict=True)):
        assert a == b, f"period {period} differs"


# a wall-clock rig entered in a fresh process, its clock keeper held back, so that nothing but
# entering it can have run a period: which compiled functions are loaded, and the body's state
ENTERED = r"""
import json
from fesexo.hardware.sim import physics as ph
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import load_protocol

rig = SimulatedRig(load_protocol(), "S41", clock="realtime")
rig._keep_time = lambda: None  # no period of the clock's own
before = (rig.body._s.tolist(), rig.body._normals.left, rig.body.time_s)
with rig:
    loaded = sorted(f.__name__ for f in vars(ph).values() if getattr(f, "signatures", None))
    after = (rig.body._s.tolist(), rig.body._normals.left, rig.body.time_s)
print(json.dumps({"loaded": loaded, "unchanged": before == after}))
"""


def test_a_wall_clock_rig_has_its_physics_loaded_before_a_host_commands_it() -> None:
    # loading the compiled period inside a host's first commanded period took 4-8 ms from numba's
    # cache (seconds to compile without one): a served rig's first reply after its first arming came
    # later than the host waits, and every fresh served rig stopped its first calibration
    out = subprocess.run([sys.executable, "-c", ENTERED], capture_output=True, text=True, check=True)
    entered = json.loads(out.stdout)
    assert {"period", "sense", "through_gear", "muscle_torque"} <= set(entered["loaded"])
    assert entered["unchanged"]  # loading them ran no period of the rig's own body
