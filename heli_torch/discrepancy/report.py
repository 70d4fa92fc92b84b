"""Artefacts of a discovery: ``report.json``, ``report.md`` with figures, TensorBoard logs,
and the saved augmented model.

Figures (PNG, matplotlib Agg): per finding, the residual of its axis before and after
against the flight-regime variable where the effect lives (binned RMS), and one
overview of the held-out 1 s prediction RMS per axis before and after.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ..geometry import quat_rotate_inv
from .discover import Discovery
from .evaluate import AXIS_KEYS

__all__ = ["write_report", "summary_lines", "REGIME_OF"]

# the regime variable each effect lives in (for its residual plot)
REGIME_OF = {
    "translational_lift": "airspeed_m_s", "ground_effect": "height_m", "rotor_speed_droop": "collective",
    "quadratic_drag": "airspeed_m_s", "wind": "airspeed_m_s", "actuator_lag": "rate_rad_s",
    "collective_yaw_coupling": "collective", "cyclic_cross_coupling": "rate_rad_s", "mass_change": "time_s",
    "cg_offset": "collective", "unexplained": "time_s", "changing_wind": "time_s", "recording_latency": "rate_rad_s",
    "gyro_bias": "rate_rad_s", "attitude_offset": "collective", "control_scaling": "rate_rad_s",
    "control_saturation": "rate_rad_s", "mass_offset": "collective", "inertia_offset": "rate_rad_s",
}  # fmt: skip


def _body_residual(d: Discovery, r: torch.Tensor) -> torch.Tensor:
    """NED linear rows -> body axes at the window centre: ``(K, M, 7)`` u v w p q r and
    the kinematic rows' norm (``att``, rad/s)."""
    return torch.cat((quat_rotate_inv(d.design.quat_c, r[..., 0:3]), r[..., 3:6], r[..., 6:9].norm(dim=-1, keepdim=True)), -1)


def _figures(d: Discovery, out: Path) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    v = d.design.valid
    rb, rf = _body_residual(d, d.selection.residual_baseline), _body_residual(d, d.selection.residual_final)
    for i, f in enumerate(d.findings):
        var = REGIME_OF[f["effect"]]
        z = d.design.regime[var][v]
        ax0 = f["axes"][0]
        ax_name = f["affected_axis"] or ("att" if ax0.startswith("kin") else {"acc_u": "u", "acc_v": "v", "acc_w": "w"}.get(ax0, ax0[-1]))
        j = AXIS_KEYS.index(ax_name)
        qs = torch.quantile(z, torch.linspace(0, 1, 11, dtype=z.dtype))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for r, lab, st in ((rb, "baseline", "-o"), (rf, "augmented", "-s")):
            e = r[..., j][v]
            cen, rms = [], []
            for b in range(10):
                m = (z >= qs[b]) & (z <= qs[b + 1])
                if int(m.sum()) > 3:
                    cen.append(float(z[m].mean()))
                    rms.append(float(torch.sqrt((e[m] ** 2).mean())))
            ax.plot(cen, rms, st, label=lab)
        unit = "m/s^2" if j < 3 else ("rad/s^2" if j < 6 else "rad/s")
        ax.set_xlabel(var)
        ax.set_ylabel(f"RMS residual acc_{ax_name} ({unit})")
        ax.set_title(f"{i + 1}. {f['effect']}: residual before / after")
        ax.legend()
        fig.tight_layout()
        name = f"finding_{i + 1}_{f['effect']}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        figs.append((name, f"{f['effect']} residual vs {var}"))
    if d.fit:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        xs = range(len(AXIS_KEYS))
        for k, (lab, off) in enumerate((("baseline", -0.2), ("augmented", 0.2))):
            ax.bar([x + off for x in xs], [d.fit[lab]["multi_step_rmse"][a] for a in AXIS_KEYS], 0.4, label=lab)
        ax.set_xticks(list(xs), [f"{a} ({'m/s' if i < 3 else ('rad/s' if i < 6 else 'rad')})" for i, a in enumerate(AXIS_KEYS)])
        ax.set_ylabel(f"{d.fit['baseline']['horizon_s']:g} s prediction RMS")
        ax.set_title("held-out open-loop prediction error")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "fit.png", dpi=90)
        plt.close(fig)
        figs.append(("fit.png", "held-out prediction RMS per axis"))
    return figs


def summary_lines(report: dict) -> list[str]:
    """A few printable lines: what was found and how much the fit improved."""
    lines = []
    if not report["findings"]:
        lines.append("no findings: the model fits the recordings within the noise")
    for i, f in enumerate(report["findings"]):
        co = ", ".join(f"{k} = {c['value']:.4g} +- {c['stderr']:.2g}" for k, c in f["coefficients"].items())
        lines.append(f"{i + 1}. {f['effect']} on {'/'.join(f['axes'])}: explains {100 * f['variance_explained']:.1f} % "
                     f"of the residual there" + (f" ({co})" if co else ""))  # fmt: skip
        lines.append(f"   {f['explanation']}")
        if f.get("indistinguishable_from"):
            lines.append("   these flights explain it as well by: " + ", ".join(a["effect"] for a in f["indistinguishable_from"])
                         + " (fly richer excitation to tell them apart)")  # fmt: skip
        if f.get("held_at_zero"):
            lines.append("   held at 0 by its physical sign: " + ", ".join(f["held_at_zero"]))
        if "fit_in_regime" in f:
            a = f["affected_axis"]
            b, g = f["fit_in_regime"]["baseline"][a], f["fit_in_regime"]["augmented"][a]
            lines.append(f"   1 s prediction RMS on {a} where it acts: {b:.3g} -> {g:.3g} ({_pct(b, g)})")
    if report["fit"]:
        b, g = report["fit"]["baseline"]["multi_step_rmse"], report["fit"]["augmented"]["multi_step_rmse"]
        lines.append("held-out 1 s prediction RMS per axis, baseline -> augmented: "
                     + ", ".join(f"{a} {b[a]:.3g} -> {g[a]:.3g}" for a in AXIS_KEYS))  # fmt: skip
        if report["fit"].get("adaptive_terms"):
            lines.append("  (" + ", ".join(report["fit"]["adaptive_terms"]) + ": per-flight, estimated on each held-out "
                         "flight from its own past frames)")  # fmt: skip
    return lines


def _pct(b: float, g: float) -> str:
    return f"{100 * (1 - g / b):+.0f} %".replace("+", "-", 1) if b > 0 and math.isfinite(g) else "n/a"


def _markdown(report: dict, figs: list) -> str:
    md = ["# Sim-to-real discrepancy report", ""]
    md += ["## Findings", ""]
    if not report["findings"]:
        md.append("No findings: the model fits the recordings within the noise.")
    for i, f in enumerate(report["findings"]):
        md.append(f"### {i + 1}. `{f['effect']}` ({', '.join(f['axes'])})")
        md.append("")
        md.append(f["explanation"])
        md.append("")
        md.append(f"- variance explained: {100 * f['variance_explained']:.1f} %; CV gain {100 * f['cv_gain']:.1f} %; "
                  f"Wald chi2 {f['wald_chi2']:.1f}")  # fmt: skip
        for a in f.get("indistinguishable_from") or ():
            md.append(f"- these flights cannot tell it apart from `{a['effect']}` (CV gain {100 * a['cv_gain']:.1f} %, "
                      f"paired block t = {a['t']:.2f}): fly richer excitation to separate them")  # fmt: skip
        held = set(f.get("held_at_zero") or ())
        for k, c in f["coefficients"].items():
            md.append(f"- `{k}` = 0, held there by its physical sign (its free estimate had the wrong one)" if k in held
                      else f"- `{k}` = {c['value']:.5g} ± {c['stderr']:.2g}")  # fmt: skip
        for k, v in f["hyper"].items():
            md.append(f"- `{k}` = {v}")
        w = f["where"]
        md.append(f"- where: episodes {w['episodes']}; regime " + ", ".join(f"{k} in {v}" for k, v in w["regime"].items()))
        if "fit_in_regime" in f:
            a = f["affected_axis"]
            md.append(f"- 1 s prediction RMS on `{a}` where it acts: {f['fit_in_regime']['baseline'][a]:.4g} -> "
                      f"{f['fit_in_regime']['augmented'][a]:.4g}")  # fmt: skip
        md.append("")
    if report["fit"]:
        md += ["## Held-out fit", "", "| axis | one-step baseline | one-step augmented | 1 s baseline | 1 s augmented |",
               "|---|---|---|---|---|"]  # fmt: skip
        fb, fa = report["fit"]["baseline"], report["fit"]["augmented"]
        for a in AXIS_KEYS:
            md.append(f"| {a} | {fb['one_step_rmse'][a]:.4g} | {fa['one_step_rmse'][a]:.4g} | "
                      f"{fb['multi_step_rmse'][a]:.4g} | {fa['multi_step_rmse'][a]:.4g} |")  # fmt: skip
        md.append("")
    md += ["## Where predictions and recordings disagree (baseline)", ""]
    loc = report["locate"]
    md.append("Mean chi2/dof per residual row: " + ", ".join(f"{k} {v}" for k, v in loc["axes"].items()))
    md.append(f"Flagged windows: {len(loc['windows'])}; regimes with excess: "
              + "; ".join(f"{r['variable']} {r['range']} ({', '.join(r['axes'])})" for r in loc["regimes"][:10]))  # fmt: skip
    md.append("")
    md += ["## Figures", ""] + [f"![{cap}]({name})" for name, cap in figs]
    return "\n".join(md) + "\n"


def _tensorboard(d: Discovery, report: dict, out: Path) -> None:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # pragma: no cover
        return
    w = SummaryWriter(str(out / "tensorboard"))
    try:
        for i, f in enumerate(report["findings"]):
            w.add_scalar(f"findings/variance_explained/{f['effect']}", f["variance_explained"], i)
        if report["fit"]:
            for lab in ("baseline", "augmented"):
                for a in AXIS_KEYS:
                    w.add_scalar(f"fit/multi_step_rmse/{a}/{lab}", report["fit"][lab]["multi_step_rmse"][a], 0)
                    w.add_scalar(f"fit/one_step_rmse/{a}/{lab}", report["fit"][lab]["one_step_rmse"][a], 0)
        rb, rf = _body_residual(d, d.selection.residual_baseline), _body_residual(d, d.selection.residual_final)
        v = d.design.valid
        for j, a in enumerate(AXIS_KEYS):
            w.add_histogram(f"residual/{a}/baseline", rb[..., j][v], 0)
            w.add_histogram(f"residual/{a}/augmented", rf[..., j][v], 0)
        w.add_text("report", "\n".join(summary_lines(report)), 0)
    finally:
        w.close()


def write_report(d: Discovery, out_dir: str | Path, figures: bool = True) -> dict:
    """Write ``report.json``, ``report.md`` (+ PNG figures), ``tensorboard/`` and
    ``augmented_model.json`` into ``out_dir``; returns the report dict."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = d.report()
    report["model"]["augmented_path"] = str((out / "augmented_model.json").resolve())
    d.augmented.save(out / "augmented_model.json")
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float))
    figs = _figures(d, out) if figures else []
    (out / "report.md").write_text(_markdown(report, figs))
    _tensorboard(d, report, out)
    return report
