"""Calibration reports: Markdown text and PNG figures (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.calibration.toolweight import AXES, SensorFit, quasi_static_summary

_SCALE = np.array([1e3] * 3 + [1e3] * 3)  # N -> mN, N·m -> N·mm
_UNIT = ["mN"] * 3 + ["N·mm"] * 3


def tool_weight_markdown(reports: dict[str, Any]) -> str:
    lines = ["## Tool-weight calibration", ""]
    lat = reports.get("pose_latency")
    if isinstance(lat, dict):
        if lat.get("used"):
            extra = (f": the moving samples' RMS at the tip {lat['rmse_at_zero_mN']:.1f} mN unshifted, "
                     f"{lat['rmse_at_latency_mN']:.1f} mN shifted" if "rmse_at_zero_mN" in lat else "")
            lines += [f"Robot pose latency {lat['latency_s'] * 1e3:.1f} ms ({lat['reason']}){extra}. The compensator "
                      "pairs each drill sample with the pose stamped this much later.", ""]
        else:
            lines += [f"Robot pose latency: not estimated ({lat.get('reason', '')}); 0 is stored.", ""]
        if lat.get("inertia_used"):
            lines += [f"Inertial mass {lat['inertia_scale']:.3f} × the drill's static fit ({lat['inertia_reason']}): "
                      "the compensator's d'Alembert load uses it; the static fit also weighs the cable's pull.", ""]
            mass = (reports.get("drill") or {}).get("physics", {}).get("mass_kg")
            com = lat.get("inertia_com_m")
            if isinstance(mass, (int, float)):
                lines += [f"Tool and cable apart (drill sensor): the rigid tool {1e3 * lat['inertia_scale'] * mass:.1f} g "
                          f"(moves with the robot), what hangs from it {1e3 * (1 - lat['inertia_scale']) * mass:+.1f} g "
                          f"(static only) of the static fit's {1e3 * mass:.1f} g; the tool's own centre of mass "
                          + (f"{[round(1e3 * x, 1) for x in com]} mm ({lat.get('inertia_com_reason', '')})" if com
                             else f"not told ({lat.get('inertia_com_reason', 'not asked')}): the static fit's")
                          + ".", ""]
        elif "inertia_reason" in lat:
            lines += [f"Inertial mass: the static fit's ({lat['inertia_reason']}).", ""]
    for sensor, r in reports.items():
        if not isinstance(r, dict) or "physics" not in r:
            continue
        ph, bp = r["physics"], r["bernstein"]
        rg = r["range"]
        qs = r.get("quasi_static") or {}
        kept = f" ({quasi_static_summary(qs)})" if qs else ""
        lines += [
            f"### {sensor} sensor",
            f"{r['samples']} samples{kept} from {len(r['trials'])} trial(s); held-out errors from {r['folds']}-fold CV "
            f"grouped by {r['cv_groups']}; calibrated range roll {rg['roll_deg'][0]:.1f}..{rg['roll_deg'][1]:.1f} deg, "
            f"tilt {rg['tilt_deg'][0]:.1f}..{rg['tilt_deg'][1]:.1f} deg.",
            "",
            f"Physics model: mass {ph['mass_kg'] * 1e3:.1f} g (± {ph['conditioning']['mass_se_kg'] * 1e3:.2f}), "
            f"centre of mass ({', '.join(f'{v * 1e3:.2f}' for v in ph['com_m'])}) mm, "
            f"force-design condition {ph['conditioning']['force_design']:.1f}, "
            f"gravity direction spread {ph['conditioning']['gravity_spread_deg']:.1f} deg.",
        ]
        lines += [f"> {n}" for n in ph.get("notes", [])]
        lines += [
            "",
            f"Bernstein degree per axis {bp['axis_degrees']} (stored at {bp['degree']}).",
            "",
            "| model | " + " | ".join(f"{a} RMSE ({u})" for a, u in zip(AXES, _UNIT, strict=True)) + " |",
            "|---|" + "---|" * 6,
        ]
        for name, key in (("physics", ph), ("Bernstein", bp)):
            h = key["heldout"]
            lines.append(f"| {name} RMSE | " + " | ".join(f"{v * s:.3f}" for v, s in zip(h["rmse"], _SCALE, strict=True)) + " |")
            lines.append(f"| {name} max | " + " | ".join(f"{v * s:.3f}" for v, s in zip(h["max"], _SCALE, strict=True)) + " |")
        lines.append("| physics / Bernstein | " + " | ".join(f"{v:.1f}×" for v in r["ratio_physics_over_bernstein"]) + " |")
        pl = r.get("plausibility")
        if pl:
            lines.append("| noise floor | " + " | ".join(f"{v * s:.3f}" for v, s in zip(pl["noise_floor"], _SCALE, strict=True))
                         + " |")
            conv = "; ".join(f"{c}: {v['force_rmse'] * 1e3:.1f} mN, {v['mass_kg'] * 1e3:.0f} g"
                             for c, v in pl.get("conventions", {}).items())
            lines += ["", f"Roll/tilt convention {r.get('convention', 'roll-tilt')}: the physics fit is "
                          f"{pl['worst_force_ratio']:.1f}× what the noise floor and the Bernstein fit allow on the "
                          f"force axes ({'plausible' if pl['plausible'] else 'IMPLAUSIBLE'}; limit {pl['limit']:g}×). "
                          f"Both conventions, in-sample force RMSE and mass: {conv}."]
        lines.append("")
    return "\n".join(lines)


def tool_weight_figure(fits: Sequence[SensorFit], path: Path) -> Path:
    """Held-out error vs roll and tilt for both models, per sensor (the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2 * len(fits), 2, figsize=(11, 4.2 * len(fits)), squeeze=False)
    for i, f in enumerate(fits):
        for j, (xs, xname) in enumerate(((f.roll, "roll"), (f.tilt, "tilt"))):
            for k, (sl, unit, title) in enumerate(((slice(0, 3), "mN", "force"), (slice(3, 6), "N·mm", "torque"))):
                ax = axes[2 * i + k, j]
                ep = np.linalg.norm(f.resid_physics[:, sl], axis=1) * 1e3
                eb = np.linalg.norm(f.resid_bernstein[:, sl], axis=1) * 1e3
                ax.scatter(np.degrees(xs), ep, s=2, alpha=0.4, label="physics (PBA)", color="tab:red")
                ax.scatter(np.degrees(xs), eb, s=2, alpha=0.4, label="Bernstein (BP)", color="tab:blue")
                ax.set_xlabel(f"{xname} (deg)")
                ax.set_ylabel(f"|{title} error| ({unit})")
                ax.set_yscale("log")
                ax.set_title(f"{f.sensor}: held-out {title} error vs {xname}")
                ax.legend(markerscale=4, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def hand_force_figure(report: dict[str, Any], path: Path) -> Path:
    """Table 1 as bars: percent RMSE improvement per axis per model, per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(report["table1"])
    fig, axes = plt.subplots(1, len(variants), figsize=(6 * len(variants), 4), squeeze=False)
    for ax, variant in zip(axes[0], variants, strict=True):
        rows = report["table1"][variant]
        w = 0.8 / max(len(rows), 1)
        x = np.arange(6)
        for i, (kind, r) in enumerate(rows.items()):
            ax.bar(x + i * w, r["improvement_pct"], w, label=kind)
            ax.scatter(x + i * w, r["deployed_improvement_pct"], marker="_", color="k", s=60)
        ax.set_xticks(x + w * (len(rows) - 1) / 2, ["fx", "fy", "fz", "τx", "τy", "τz"])
        ax.set_ylabel("RMSE improvement on held-out trials (%)")
        ax.set_title(f"{variant} (— = deployed, linear outside domain)")
        ax.axhline(0, color="k", lw=0.5)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
