"""Benchmark reports: a campaign's summary table, its files (CSV, JSON, PNG) and its figure."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._output import atomic_write, write_text
from .campaigns import CAMPAIGNS, BenchError

if TYPE_CHECKING:
    from .campaigns import CampaignResult

__all__ = ["summarize", "format_summary", "write_outputs", "plot_campaign"]

#: line colours of the methods in every figure
COLORS = {"svd": "tab:orange", "graph": "tab:blue", "graph+drift": "tab:green"}


def _vals(rows, key, scale=1.0):
    v = [r.get(key) for r in rows if r.get(key) is not None and not r.get("error")]
    return np.array(v, float) * scale


def _stat(fn, a):
    return None if a.size == 0 else float(fn(a))


def _group(rows, *keys):
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    return groups


def summarize(name: str, rows: Sequence[Mapping[str, Any]]) -> list[dict]:
    """The summary table of campaign ``name`` from its rows (see the module docstring)."""
    out = []
    if name == "paper":
        for (noise, method), rs in _group(rows, "noise", "method").items():
            p, a = _vals(rs, "final_position_error_m", 1e3), _vals(rs, "final_rotation_error_deg")
            out.append({"noise": noise, "method": method, "trials": len(rs), "failed": sum(bool(r.get("error")) for r in rs),
                        "median_final_position_mm": _stat(np.median, p), "worst_final_position_mm": _stat(np.max, p),
                        "median_final_rotation_deg": _stat(np.median, a), "worst_final_rotation_deg": _stat(np.max, a),
                        "median_trajectory_rmse_mm": _stat(np.median, _vals(rs, "trajectory_rmse_position_m", 1e3)),
                        "median_contact_rmse_mm": _stat(np.median, _vals(rs, "contact_rmse_m", 1e3)),
                        "median_seconds": _stat(np.median, _vals(rs, "seconds"))})
    elif name == "sweep":
        for (axis, scale, rate, method), rs in sorted(
                _group(rows, "axis", "noise_scale", "rate", "method").items(), key=lambda kv: tuple(map(str, kv[0]))):
            out.append({"axis": axis, "noise_scale": scale, "rate": rate, "method": method, "trials": len(rs),
                        "failed": sum(bool(r.get("error")) for r in rs),
                        "median_final_position_mm": _stat(np.median, _vals(rs, "final_position_error_m", 1e3)),
                        "median_final_rotation_deg": _stat(np.median, _vals(rs, "final_rotation_error_deg")),
                        "median_trajectory_rmse_mm": _stat(np.median, _vals(rs, "trajectory_rmse_position_m", 1e3)),
                        "median_contact_rmse_mm": _stat(np.median, _vals(rs, "contact_rmse_m", 1e3))})
        out.sort(key=lambda d: (d["axis"], d["noise_scale"] if d["axis"] == "noise" else d["rate"], d["method"]))
    elif name == "nees":
        from scipy.stats import chi2

        from ..evaluate import nees_interval

        for (noise, method), rs in _group(rows, "noise", "method").items():
            e = _vals(rs, "final_pose_nees")
            lo, hi = nees_interval(len(e)) if e.size else (None, None)
            out.append({"noise": noise, "method": method, "trials": len(rs), "failed": sum(bool(r.get("error")) for r in rs),
                        "with_covariance": int(e.size), "mean_nees": _stat(np.mean, e),
                        "interval_low": lo, "interval_high": hi,
                        "consistent": None if not e.size else bool(lo <= e.mean() <= hi),
                        "median_nees": _stat(np.median, e),
                        "fraction_above_chi2_95": None if not e.size else float(np.mean(e > chi2.ppf(0.95, 6))),
                        "median_final_position_mm": _stat(np.median, _vals(rs, "final_position_error_m", 1e3))})
    elif name == "honesty":
        out = _honesty_summary(rows)
    elif name == "bound":
        out = _bound_summary(rows)
    elif name == "speed":
        for (dur, method), rs in sorted(_group(rows, "duration", "method").items(), key=lambda kv: (kv[0][0], kv[0][1])):
            out.append({"duration_s": dur, "method": method, "frames": _stat(np.max, _vals(rs, "frames")),
                        "failed": sum(bool(r.get("error")) for r in rs),
                        "not_converged": sum(r.get("converged") is False for r in rs),
                        "wall_s": _stat(np.median, _vals(rs, "wall_s")),
                        "solver_s": _stat(np.median, _vals(rs, "solver_seconds")),
                        "peak_rss_mb": _stat(np.max, _vals(rs, "peak_rss_mb")),
                        "rss_increase_mb": _stat(np.max, _vals(rs, "rss_increase_mb")),
                        "final_position_mm": _stat(np.median, _vals(rs, "final_position_error_m", 1e3))})
    else:
        raise BenchError(f"unknown campaign {name!r}; choose one of {', '.join(CAMPAIGNS)}")
    return out


def _honesty_summary(rows) -> list[dict]:
    """Per (profile, rate, method): mean NEES (correlated and white) against the 95 % interval, and the final
    position errors with the graph's median as a fraction of the SVD baseline's on the same trials."""
    from ..evaluate import nees_interval

    out = []
    groups = _group(rows, "noise", "rate", "method")
    for (noise, rate, method), rs in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        e, w = _vals(rs, "final_pose_nees"), _vals(rs, "final_pose_nees_white")
        p = _vals(rs, "final_position_error_m", 1e3)
        svd = _vals(groups.get((noise, rate, "svd"), []), "final_position_error_m", 1e3)
        lo, hi = nees_interval(len(e)) if e.size else (None, None)
        out.append({"noise": noise, "rate": rate, "method": method, "trials": len(rs),
                    "failed": sum(bool(r.get("error")) for r in rs), "mean_nees": _stat(np.mean, e),
                    "interval_low": lo, "interval_high": hi,
                    "consistent": None if not e.size else bool(lo <= e.mean() <= hi),
                    "mean_nees_white": _stat(np.mean, w),
                    "median_final_position_mm": _stat(np.median, p), "worst_final_position_mm": _stat(np.max, p),
                    "median_vs_svd": None if not (p.size and svd.size) else float(np.median(p) / np.median(svd)),
                    "median_em_slow_mm": _stat(np.median, _vals(rs, "em_slow_mm")),
                    "median_em_wobble_mrad": _stat(np.median, _vals(rs, "em_wobble_mrad"))})
    return out


def _rms(a: np.ndarray) -> float | None:
    return None if a.size == 0 else float(np.sqrt(np.mean(a * a)))


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else a / b


def _bound_summary(rows) -> list[dict]:
    """Per (profile, rate, method): the final pose's error against the Cramér–Rao bound — the mean of
    ``e^T CRB^-1 e`` (6 for an efficient estimator; its 95 % interval over the trials if so), the RMS final position
    and rotation errors over the RMS of the bound's std (1 for an efficient estimator), whether both are within
    1.3, how the method's own final covariance compares with the bound (its smallest generalised eigenvalue
    against it: below 1 claims more than any unbiased estimator can know), the same for the graph linearised at
    the truth (its own sandwich, and its true covariance under the simulator's errors, which the Cramér–Rao
    theorem puts above the bound), and the bound's time per trial."""
    from ..evaluate import nees_interval

    out = []
    for (noise, rate, method), rs in sorted(_group(rows, "noise", "rate", "method").items(),
                                            key=lambda kv: tuple(map(str, kv[0]))):
        ok = [r for r in rs if not r.get("error") and r.get("crb_whitened") is not None]
        e = _vals(ok, "crb_whitened")
        lo, hi = nees_interval(len(e)) if e.size else (None, None)
        p_ratio = _ratio(_rms(_vals(ok, "final_position_error_m", 1e3)), _rms(_vals(ok, "crb_position_std_m", 1e3)))
        a_ratio = _ratio(_rms(_vals(ok, "final_rotation_error_deg")), _rms(_vals(ok, "crb_rotation_std_deg")))
        cmin, tmin = _vals(ok, "cov_over_crb_min"), _vals(ok, "true_cov_over_crb_min")
        out.append({"noise": noise, "rate": rate, "method": method, "trials": len(rs),
                    "failed": sum(bool(r.get("error")) for r in rs), "with_bound": len(ok),
                    "mean_whitened": _stat(np.mean, e), "interval_low": lo, "interval_high": hi,
                    "rms_position_mm": _rms(_vals(ok, "final_position_error_m", 1e3)),
                    "rms_crb_position_mm": _rms(_vals(ok, "crb_position_std_m", 1e3)), "position_ratio": p_ratio,
                    "rms_rotation_deg": _rms(_vals(ok, "final_rotation_error_deg")),
                    "rms_crb_rotation_deg": _rms(_vals(ok, "crb_rotation_std_deg")), "rotation_ratio": a_ratio,
                    "within_1_3": None if p_ratio is None or a_ratio is None else bool(max(p_ratio, a_ratio) <= 1.3),
                    "median_cov_over_crb_min": _stat(np.median, cmin),
                    "cov_below_crb": None if not cmin.size else float(np.mean(cmin < 1.0)),
                    "median_sandwich_truth_over_crb_min": _stat(np.median, _vals(ok, "sandwich_truth_over_crb_min")),
                    "median_true_cov_over_crb_min": _stat(np.median, tmin),
                    "true_cov_below_crb": None if not tmin.size else float(np.mean(tmin < 1.0)),
                    "median_crb_seconds": _stat(np.median, _vals(ok, "crb_seconds")),
                    "median_seconds": _stat(np.median, _vals(ok, "seconds"))})
    return out


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == int(v) and abs(v) >= 10:
            return f"{v:.0f}"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def format_summary(result: CampaignResult) -> str:
    """The campaign's summary as a plain-text table, with its title, trial count and wall time."""
    from ..evaluate import text_table

    s = result.summary
    head = f"{result.campaign.name}: {result.campaign.title}{' (quick)' if result.campaign.quick else ''}"
    info = (f"{len(result.campaign.trials)} trials, {len(result.rows)} rows, {len(result.failures)} failed, "
            f"{result.seconds:.1f} s on {result.executor}")
    if not s:
        return f"{head}\n{info}\n(no results)"
    keys = list(s[0])
    table = text_table([keys] + [[_fmt(d.get(k)) for k in keys] for d in s])
    lines = [head, info, table]
    if result.campaign.name == "nees":
        lines.append("consistent = the mean NEES lies in the 95 % chi-square interval of an honest 6-dof covariance")
    errs = sorted({r["error"] for r in result.failures})
    if errs:
        lines.append("failures: " + "; ".join(errs[:3]) + (" ..." if len(errs) > 3 else ""))
    return "\n".join(lines)


def _write_csv(path: Path, rows: Sequence[Mapping]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with atomic_write(path, "the campaign's table") as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


def write_outputs(result: CampaignResult, out: str | Path, command: str | None = None) -> dict[str, Path]:
    """Write ``<name>.csv`` (every row), ``<name>_summary.csv``, ``<name>.json`` and ``<name>.png`` in ``out``,
    each through :func:`dualgrasp_fg._output.atomic_write` (an earlier campaign's file is replaced whole or kept)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = result.campaign.name
    paths = {"rows": out / f"{n}.csv", "summary": out / f"{n}_summary.csv", "json": out / f"{n}.json",
             "plot": out / f"{n}.png"}
    _write_csv(paths["rows"], result.rows)
    _write_csv(paths["summary"], result.summary)
    from ..model import jsonable

    doc = {"campaign": n, "title": result.campaign.title, "quick": result.campaign.quick,
           "command": command, "executor": result.executor, "seconds": result.seconds, "machine": result.machine,
           "trials": list(result.campaign.trials), "summary": list(result.summary), "rows": list(result.rows)}
    write_text(paths["json"], json.dumps(jsonable(doc), indent=1), "the campaign's results")
    plot_campaign(result, paths["plot"])
    return paths


# -- plots ------------------------------------------------------------------------------------------------
def plot_campaign(result: CampaignResult, path: str | Path | None = None):
    """The campaign's figure (matplotlib ``Figure``), saved as PNG when ``path`` is given."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows = [r for r in result.rows if not r.get("error")]
    methods = sorted({r["method"] for r in result.rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    draw = _PLOTS.get(result.campaign.name)
    if draw is not None:
        fig.suptitle(draw(axes, result, rows, methods))
    fig.tight_layout()
    if path is not None:
        with atomic_write(path, "the campaign's figure") as tmp:
            fig.savefig(tmp, dpi=110, format=Path(path).suffix.lstrip(".") or "png")
        plt.close(fig)
    return fig


def _log_y(ax) -> None:
    """A log y axis labelled 1, 2, 5 per decade in plain numbers."""
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


def _plot_paper(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """Box plots of the final position and rotation errors per method (default noise only)."""
    rows = [r for r in rows if r.get("noise", "default") == "default"]
    for ax, key, scale, label in ((axes[0], "final_position_error_m", 1e3, "final position error [mm]"),
                                  (axes[1], "final_rotation_error_deg", 1.0, "final rotation error [deg]")):
        data = [_vals([r for r in rows if r["method"] == m], key, scale) for m in methods]
        for i, (m, d) in enumerate(zip(methods, data)):
            if d.size:
                ax.boxplot([d], positions=[i], widths=0.5)
                ax.plot(np.full(d.size, i) + 0.08 * np.linspace(-1, 1, d.size), d, "o",
                        color=COLORS.get(m, "k"), alpha=0.7)
        ax.set_xticks(range(len(methods)), methods)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    return "Final pose error per seed (bottle, default noise)"


def _plot_sweep(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """The median final position error against the noise scale and against the sample rate (log-log)."""
    from matplotlib.ticker import NullFormatter

    for ax, axis, xkey, xlabel in ((axes[0], "noise", "noise_scale", "diode noise [x default sigma]"),
                                   (axes[1], "rate", "rate", "sample rate [Hz]")):
        for m in methods:
            pts = [d for d in result.summary if d["axis"] == axis and d["method"] == m
                   and d["median_final_position_mm"] is not None]
            if pts:
                ax.plot([d[xkey] for d in pts], [d["median_final_position_mm"] for d in pts], "o-",
                        color=COLORS.get(m, "k"), label=m)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("median final position error [mm]")
        if not ax.lines:
            ax.text(0.5, 0.5, "not in this run", ha="center", va="center", transform=ax.transAxes)
            continue
        xs = sorted({float(x) for line in ax.lines for x in line.get_xdata()})
        ax.set_xscale("log")
        _log_y(ax)
        ax.set_xticks(xs, [f"{x:g}" for x in xs])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    return "Accuracy against noise and sample rate (bottle, 10 grasps)"


def _plot_nees(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """The final pose NEES: histogram against chi-square(6), and each group's mean in its 95 % interval."""
    from scipy.stats import chi2

    hist_noise = "gaussian" if any(r.get("noise") == "gaussian" for r in rows) else None
    for m in methods:
        e = _vals([r for r in rows if r["method"] == m and (hist_noise is None or r.get("noise") == hist_noise)],
                  "final_pose_nees")
        if e.size:
            axes[0].hist(np.clip(e, 0, 60), bins=30, range=(0, 60), density=True, alpha=0.5,
                         color=COLORS.get(m, "k"), label=f"{m} (mean {e.mean():.1f})")
    x = np.linspace(0, 60, 300)
    axes[0].plot(x, chi2.pdf(x, 6), "k-", label="chi-square, 6 dof")
    axes[0].set_xlabel(f"final pose NEES ({hist_noise or 'all'} noise; clipped at 60)")
    axes[0].legend()
    labels = []
    for i, d in enumerate([d for d in result.summary if d["mean_nees"] is not None]):
        labels.append(f"{d['method']}\n{d.get('noise')}")
        axes[1].errorbar([i], [6.0], yerr=[[6.0 - d["interval_low"]], [d["interval_high"] - 6.0]], fmt="none",
                         ecolor="gray", capsize=8)
        axes[1].plot([i], [d["mean_nees"]], "o", color=COLORS.get(d["method"], "k"), ms=9)
    axes[1].set_xticks(range(len(labels)), labels)
    _log_y(axes[1])
    axes[1].set_ylabel("mean NEES (gray: 95 % interval if honest)")
    return "Covariance honesty of the final pose"


def _plot_honesty(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """Each group's mean NEES, correlated and white, in its 95 % interval; and the final position errors."""
    graph = [d for d in result.summary if d["mean_nees"] is not None]
    labels = []
    for i, d in enumerate(graph):
        labels.append(f"{d['noise']}\n{d['rate']:g} Hz")
        axes[0].errorbar([i], [6.0], yerr=[[6.0 - d["interval_low"]], [d["interval_high"] - 6.0]], fmt="none",
                         ecolor="gray", capsize=8)
        axes[0].plot([i], [d["mean_nees"]], "o", color=COLORS.get("graph", "k"), ms=9,
                     label="correlated (default)" if i == 0 else None)
        if d.get("mean_nees_white") is not None:
            axes[0].plot([i], [d["mean_nees_white"]], "x", color="k", ms=9, label="white" if i == 0 else None)
    axes[0].set_xticks(range(len(labels)), labels)
    _log_y(axes[0])
    axes[0].set_ylabel("graph: mean final-pose NEES (gray: 95 % interval)")
    axes[0].legend()
    groups = sorted({(r.get("noise"), r.get("rate")) for r in rows}, key=lambda k: tuple(map(str, k)))
    for m in methods:
        meds = [np.median(_vals([r for r in rows if (r.get("noise"), r.get("rate")) == g and r["method"] == m],
                                "final_position_error_m", 1e3) if g else np.nan) for g in groups]
        axes[1].plot(range(len(groups)), meds, "o-", color=COLORS.get(m, "k"), label=m)
    axes[1].set_xticks(range(len(groups)), [f"{n}\n{r:g} Hz" for n, r in groups])
    axes[1].set_ylabel("median final position error [mm]")
    axes[1].legend()
    return "Covariance honesty under the measured error model, and accuracy"


def _plot_bound(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """Each group's RMS final position and rotation error over the bound's RMS std (1: efficient; 1.3: the
    target), and every trial's final position error against the bound's std."""
    groups = sorted({(d["noise"], d["rate"]) for d in result.summary}, key=lambda k: tuple(map(str, k)))
    for k, m in enumerate(methods):
        for key, mark in (("position_ratio", "o"), ("rotation_ratio", "s")):
            ys = [next((d[key] for d in result.summary if (d["noise"], d["rate"]) == g and d["method"] == m), None)
                  for g in groups]
            xs = [i + 0.1 * (k - 0.5) for i, y in enumerate(ys) if y is not None]
            axes[0].plot(xs, [y for y in ys if y is not None], mark, color=COLORS.get(m, "k"), ms=8,
                         label=f"{m} {key.split('_')[0]}")
    for y, style in ((1.0, "-"), (1.3, "--")):
        axes[0].axhline(y, color="gray", ls=style, lw=1)
    axes[0].set_xticks(range(len(groups)), [f"{n}\n{r:g} Hz" for n, r in groups])
    axes[0].set_ylabel("RMS final error / RMS bound std")
    axes[0].legend(fontsize=8)
    for m in methods:
        rs = [r for r in rows if r["method"] == m and r.get("crb_position_std_m") is not None
              and r.get("final_position_error_m") is not None]
        axes[1].loglog([r["crb_position_std_m"] * 1e3 for r in rs], [r["final_position_error_m"] * 1e3 for r in rs],
                       "o", color=COLORS.get(m, "k"), alpha=0.6, label=m)
    lim = axes[1].get_xlim()
    axes[1].plot(lim, lim, "k-", lw=1)
    axes[1].set_xlabel("bound's position std at the object [mm]")
    axes[1].set_ylabel("final position error [mm]")
    if axes[1].lines:
        axes[1].legend()
    return "The final pose against the Cramér–Rao bound"


def _plot_speed(axes, result: CampaignResult, rows: list[dict], methods: list[str]) -> str:
    """Wall time and peak memory against the recording's length."""
    for ax, key, label in ((axes[0], "wall_s", "reconstruction wall time [s]"),
                           (axes[1], "peak_rss_mb", "peak resident memory [MiB]")):
        for m in methods:
            pts = [d for d in result.summary if d["method"] == m and d[key] is not None]
            if pts:
                ax.plot([d["duration_s"] for d in pts], [d[key] for d in pts], "o-", color=COLORS.get(m, "k"), label=m)
        ax.set_xlabel("recording length [s] at 480 Hz")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    return "Speed against recording length"


#: the figure of each campaign: ``draw(axes, result, rows, methods) -> title``
_PLOTS = {"paper": _plot_paper, "sweep": _plot_sweep, "nees": _plot_nees, "honesty": _plot_honesty,
          "bound": _plot_bound, "speed": _plot_speed}
