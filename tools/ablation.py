"""The virtual arm's ablation: the ideal body, each effect alone, then all together, on one cohort.

For each body it runs `fesexo study` (calibration and the full schedule of every subject, unattended)
with the default protocol's `rig.body.effects` set to that body's, then reads `fesexo report --json`
(squared exo torque, normalized to pd, RMS error per condition at the encoder and, from the
simulator's truth, at the forearm) and `fesexo session show --json` of
each subject (calibration against the hidden truth: gravity gain, θ_rest, activation over the
recruitment curve, time to peak, torque map). Prints a Markdown table and writes the numbers as JSON.

    python tools/ablation.py --subjects 10 --out ablation      # about 4 minutes per body on 2 cores
    python tools/ablation.py --only all --conditions pd pd-fes mpc mpc-fes mpc-fes-da --out DIR
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fesexo.protocol import BODY_EFFECTS, load_protocol

MEASURES = ("mean_sq_tau_exo_nm2", "rms_error_deg")


def bodies() -> dict[str, list[str]]:
    """ideal, each effect alone, all of them."""
    out: dict[str, list[str]] = {"ideal": []}
    out.update({effect: [effect] for effect in BODY_EFFECTS})
    if len(BODY_EFFECTS) > 1:
        out["all"] = list(BODY_EFFECTS)
    return out


def fesexo(*args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "fesexo", *args], capture_output=True, text=True, check=False
    )
    if done.returncode not in (0, 2):
        raise SystemExit(f"fesexo {' '.join(args)} failed ({done.returncode}): {done.stderr[-2000:]}")
    return done.stdout


def calibration_errors(sessions: Path, subjects: list[str]) -> dict[str, float]:
    """The largest error over the cohort of each calibrated quantity against the hidden truth."""
    names = ("gravity_gain_pct", "theta_rest_deg", "static_torque_nm", "activation", "time_to_peak_pct",
             "max_torque_pct")  # fmt: skip
    rows: dict[str, list[float]] = {name: [] for name in names}
    for subject in subjects:
        summary = json.loads(fesexo("session", "show", subject, "--sessions", str(sessions), "--json"))
        est, truth = summary["calibration"], summary["truth"]
        if "torque_map" not in est:  # its calibration could not finish (counted by run_body)
            continue
        g, tg = est["gravity"], truth["gravity"]
        rows["gravity_gain_pct"].append(100 * abs(g["M_nm"] - tg["M_nm"]) / tg["M_nm"])
        rows["theta_rest_deg"].append(abs(g["theta_rest_deg"] - tg["theta_rest_deg"]))
        holding = np.array(g["holding_torque_nm"]) - np.array(tg["holding_torque_nm"])
        rows["static_torque_nm"].append(float(np.max(np.abs(holding))))
        for muscle in ("biceps", "triceps"):
            r, tr = est["recruitment"][muscle], truth["recruitment"][muscle]
            activation = np.abs(np.array(r["curve"]["activation"]) - np.array(tr["curve"]["activation"]))
            rows["activation"].append(float(activation.max()))
            rows["time_to_peak_pct"].append(
                100 * abs(r["time_to_peak_s"] - tr["time_to_peak_s"]) / tr["time_to_peak_s"]
            )
            m, tm = (
                np.array(est["torque_map"][muscle]["max_torque_nm"]),
                np.array(truth["torque_map"][muscle]["max_torque_nm"]),
            )
            rows["max_torque_pct"].append(float(np.max(100 * np.abs(m - tm) / np.maximum(np.abs(tm), 1e-9))))
    return {k: float(np.max(v)) for k, v in rows.items()}


def run_body(
    name: str, effects: list[str], subjects: int, out: Path, reuse: bool, conditions: list[str] | None = None
) -> dict[str, Any]:
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    changes: dict[str, Any] = {"rig.body.effects": effects}
    if conditions:
        changes["schedule.conditions"] = conditions
    protocol_file = load_protocol().derive(changes).save(folder / "protocol.toml")
    sessions = folder / "sessions"
    study = ["--subjects", str(subjects), "--sessions", str(sessions), "--protocol", str(protocol_file)]
    if not (reuse and sessions.exists()):
        fesexo("study", *study, "--out", str(folder / "figures"))
    report = json.loads(
        fesexo("report", "--sessions", str(sessions), "--json", "--out", str(folder / "report"))
    )
    group = report["group"]
    if group is None:
        raise SystemExit(f"{name}: no group statistics ({report['group_missing']})")
    result: dict[str, Any] = {"effects": effects, "subjects": report["n_subjects_in_group"], "conditions": {}}
    for condition in (c["name"] for c in report["conditions"]):
        result["conditions"][condition] = {
            "mean_sq_tau_exo_nm2": group["mean_sq_tau_exo_nm2"]["per_condition"][condition]["mean"],
            "normalized_sq_tau_exo": group["normalized_sq_tau_exo"]["per_condition"][condition]["mean"],
            "rms_error_deg": group["rms_error_deg"]["per_condition"][condition]["mean"],
            "rms_error_forearm_deg": group["rms_error_forearm_deg"]["per_condition"][condition]["mean"],
            "opposing_share": group.get("opposing_share", {})
            .get("per_condition", {})
            .get(condition, {})
            .get("mean"),
        }
    result["per_subject"] = {
        s["subject"]: {
            c: {k: v[k] for k in ("mean_sq_tau_exo_nm2", "rms_error_deg", "opposing_share")}
            for c, v in s["conditions"].items()
        }
        for s in report["subjects"]
    }
    ids = [s["subject"] for s in report["subjects"]]
    shown = [json.loads(fesexo("session", "show", s, "--sessions", str(sessions), "--json")) for s in ids]
    result["aborted_trials"] = sum(t["status"] == "aborted" for summary in shown for t in summary["trials"])
    result["calibration_failed"] = sorted(s["subject"] for s in shown if "torque_map" not in s["calibration"])
    result["calibration_max_error"] = calibration_errors(sessions, ids)
    return result


def markdown(results: dict[str, dict[str, Any]]) -> str:
    conditions = list(next(iter(results.values()))["conditions"])
    calibration = ["M %", "θ_rest °", "static N·m", "activation", "T_p %", "max torque %"]
    measures = "τ² (N²m²) / norm. / RMS encoder / forearm (°) / exo against FES"
    head = ["body", *[f"{c} {measures}" for c in conditions], "aborted", "not calibrated", *calibration]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name, r in results.items():
        cells = [name]
        for c in conditions:
            v = r["conditions"][c]
            sq, norm, rms = v["mean_sq_tau_exo_nm2"], v["normalized_sq_tau_exo"], v["rms_error_deg"]
            opposing = v.get("opposing_share")
            against = "" if opposing is None else f" / {100 * opposing:.0f} %"
            cells.append(f"{sq:.3f} / {norm:.2f} / {rms:.3f} / {v['rms_error_forearm_deg']:.3f}{against}")
        e = r["calibration_max_error"]
        cells += [str(r["aborted_trials"]), ", ".join(r["calibration_failed"]) or "—"]
        formats = {"gravity_gain_pct": ".1f", "theta_rest_deg": ".2f", "static_torque_nm": ".2f",
                   "activation": ".3f", "time_to_peak_pct": ".0f", "max_torque_pct": ".0f"}  # fmt: skip
        cells += [format(e[key], spec) for key, spec in formats.items()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("ablation"))
    parser.add_argument("--only", nargs="*", help="run only these bodies (ideal, an effect, all)")
    parser.add_argument("--reuse", action="store_true", help="summarize a body's existing sessions again")
    parser.add_argument(
        "--conditions", nargs="*", help="the declared conditions to schedule (default: the protocol's)"
    )
    args = parser.parse_args(argv)
    results = {}
    for name, effects in bodies().items():
        if args.only and name not in args.only:
            continue
        print(f"{name}: {effects or 'ideal body'} …", file=sys.stderr, flush=True)
        results[name] = run_body(name, effects, args.subjects, args.out, args.reuse, args.conditions)
    (args.out / "ablation.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
