"""PNG plots of ``paracoord bench water`` (matplotlib, Agg backend; report Figures 27, 36, 37, 39).

- ``flows.png`` (Figure 36): flows of the first MPC step's plan, centralized
  (blue lines) and parametric (red dashed lines), one panel per actuator;
- ``flows_closed_loop.png``: the applied flows of every step, same colours;
- ``iterations_time.png`` (Figures 37 and 39): iterations per MPC step, and
  sequential and parallel optimization time per step;
- ``scale_sweep.png`` (Figure 27): time per MPC step against the number of
  variables of the scaled networks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

#: At most this many actuator panels in the flow figures.
MAX_PANELS = 16
_STYLE = {
    "centralized": {"color": "tab:blue", "marker": "o"},
    "lbfgs": {"color": "tab:green", "marker": "s"},
    "admm": {"color": "tab:purple", "marker": "^"},
    "parametric": {"color": "tab:red", "marker": "D"},
}


def _panels(n: int) -> tuple[plt.Figure, np.ndarray]:
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()


def _flat_limits(ax: plt.Axes, *series: np.ndarray) -> None:
    """Keep flat (all-zero, rounding-level) flows from being blown up to full height."""
    values = np.concatenate([np.ravel(v) for v in series])
    values = values[np.isfinite(values)]
    if values.size and np.ptp(values) < 1e-3 * max(1.0, float(np.max(np.abs(values)))):
        mid = float(np.mean(values))
        ax.set_ylim(mid - 1.0, mid + 1.0)


def _chosen_actuators(net: Any, layout: Any) -> list[int]:
    """Interaction flows first (where coordination matters), then the others."""
    inter = [int(a) for a in layout.interactions]
    rest = [a for a in range(layout.n_actuators) if a not in set(inter)]
    return (inter + rest)[:MAX_PANELS]


def plot_flows(raw: dict[str, Any], path: Path) -> Path | None:
    """Figure 36: first-step plan, centralized against parametric."""
    traces = raw["traces"]
    if "parametric" not in traces or traces["parametric"].first_plan is None:
        return None
    central, param = traces["centralized"].first_plan, traces["parametric"].first_plan
    net, layout = raw["net"], raw["layout"]
    chosen = _chosen_actuators(net, layout)
    fig, axes = _panels(len(chosen))
    hours = np.arange(central.shape[0])
    for ax, a in zip(axes, chosen, strict=False):
        ax.step(hours, central[:, a], where="post", color="tab:blue", lw=1.6, label="centralized")
        ax.step(hours, param[:, a], where="post", color="tab:red", ls="--", lw=1.4,
                label="parametric")
        ax.set_title(net.actuators[a].id, fontsize=8)
        ax.tick_params(labelsize=7)
        _flat_limits(ax, central[:, a], param[:, a])
    axes[0].legend(fontsize=7)
    fig.supxlabel("hour of the horizon")
    fig.supylabel("flow [m3/h]")
    fig.suptitle("Plan of the first MPC step: centralized vs parametric coordination")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_closed_loop_flows(raw: dict[str, Any], path: Path) -> Path | None:
    """Applied (first-hour) flows of every MPC step, centralized against parametric."""
    traces = raw["traces"]
    if "parametric" not in traces:
        return None
    central = np.array(traces["centralized"].applied_flows)
    param = np.array(traces["parametric"].applied_flows)
    if central.shape[0] < 2:
        return None
    net, layout = raw["net"], raw["layout"]
    chosen = _chosen_actuators(net, layout)
    fig, axes = _panels(len(chosen))
    steps = np.arange(central.shape[0])
    for ax, a in zip(axes, chosen, strict=False):
        ax.plot(steps, central[:, a], color="tab:blue", lw=1.6, label="centralized")
        ax.plot(steps, param[:, a], color="tab:red", ls="--", lw=1.4, label="parametric")
        ax.set_title(net.actuators[a].id, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        _flat_limits(ax, central[:, a], param[:, a])
    axes[0].legend(fontsize=7)
    fig.supxlabel("MPC step [h]")
    fig.supylabel("applied flow [m3/h]")
    fig.suptitle("Closed loop: applied flows, centralized vs parametric coordination")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_iterations_time(report: dict[str, Any], path: Path) -> Path:
    """Figures 37 and 39: iterations and optimization time per MPC step."""
    methods = report["methods"]
    fig = plt.figure(figsize=(11, 7))
    top = fig.add_subplot(2, 1, 1)
    left = fig.add_subplot(2, 2, 3)
    right = fig.add_subplot(2, 2, 4)
    for name, row in methods.items():
        per = row["per_step"]
        style = _STYLE.get(name, {})
        steps = np.arange(1, len(per["time_s"]) + 1)
        if name != "centralized":
            top.plot(steps, per["iterations"], label=name, **style)
            if name == "parametric":
                top.plot(steps, per["effective_iterations"], ls="--", color=style["color"],
                         marker="x", label="parametric (effective)")
        left.semilogy(steps, per["time_s"], label=name, **style)
        if per["parallel_time_s"]:
            right.semilogy(steps, per["parallel_time_s"], label=name, **style)
        if name == "parametric" and per["critical_path_time_s"]:
            right.semilogy(steps, per["critical_path_time_s"], ls=":", color=style["color"],
                           label="parametric (critical-path model)")
    top.set_ylabel("iterations")
    top.set_title(f"{report['network']}, horizon {report['horizon']} h, {report['agents']} agents")
    top.legend(fontsize=8)
    left.set_title("sequential (one process)")
    right.set_title(f"parallel ({report['machine']['workers']} worker processes)")
    for ax in (left, right):
        ax.set_xlabel("MPC step")
        ax.set_ylabel("time [s]")
        ax.legend(fontsize=7)
    top.set_xlabel("MPC step")
    for ax in (top, left, right):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_newton_convergence(report: dict[str, Any], path: Path) -> Path | None:
    """Coupling residual and flat coupling rows along the Newton steps of every MPC step."""
    newton = report["methods"].get("parametric", {}).get("per_step", {}).get("newton")
    if not newton or not any(newton):
        return None
    fig, (res_ax, flat_ax) = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, len(newton)))
    for step, (log, color) in enumerate(zip(newton, colors, strict=True), start=1):
        if not log:
            continue
        k = np.arange(1, len(log) + 1)
        residual = np.array([max(e["residual"], 1e-300) for e in log])
        full = np.array([abs(e.get("t", 0.0) - 1.0) <= 1e-6 for e in log])
        label = f"step {step}" + (" (cold)" if step == 1 else "")
        res_ax.semilogy(k, residual, color=color, label=label)
        res_ax.semilogy(k[full], residual[full], "o", color=color, ms=4)
        steps = [(i, e["flat_rows"]) for i, e in zip(k, log, strict=True) if "flat_rows" in e]
        if steps:
            flat_ax.plot(*zip(*steps, strict=True), color=color, label=label)
    res_ax.set_title("coupling residual before each Newton step\n"
                     "(dots: full steps, t = 1; last point: where the solve stopped)",
                     fontsize=10)
    res_ax.set_ylabel("max |sum M x - n|")
    flat_ax.set_title("coupling rows without curvature")
    flat_ax.set_ylabel("rows")
    for ax in (res_ax, flat_ax):
        ax.set_xlabel("Newton step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    flat_ax.legend(fontsize=7)
    fig.suptitle(f"{report['network']}, horizon {report['horizon']} h: parametric Newton steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(report: dict[str, Any], raw: dict[str, Any], directory: str | Path) -> list[Path]:
    """All plots of one bench run into ``directory`` (created if missing)."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_flows(raw, out / "flows.png"),
        plot_closed_loop_flows(raw, out / "flows_closed_loop.png"),
        plot_iterations_time(report, out / "iterations_time.png"),
        plot_newton_convergence(report, out / "newton_convergence.png"),
    ]
    return [p for p in paths if p is not None]


def plot_scale_sweep(report: dict[str, Any], directory: str | Path) -> list[Path]:
    """Figure 27: mean time per MPC step against the number of variables."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    cases = report["sweep"]
    sizes = [c["qp"]["variables"] for c in cases]
    fig, ax = plt.subplots(figsize=(7, 5))
    names = list(cases[0]["methods"]) if cases else []
    for name in names:
        style = _STYLE.get(name, {})
        seq = [c["methods"][name]["mean_time_s"] for c in cases]
        ax.loglog(sizes, seq, label=f"{name} (sequential)", **style)
        par = [c["methods"][name]["parallel_time_s"] for c in cases]
        if name != "centralized" and all(v is not None for v in par):
            ax.loglog(sizes, par, ls="--", color=style.get("color"), marker=style.get("marker"),
                      label=f"{name} (parallel)")
        if name == "parametric":
            crit = [c["methods"][name]["critical_path_time_s"] for c in cases]
            ax.loglog(sizes, crit, ls=":", color=style.get("color"),
                      label="parametric (critical-path model)")
        failed = [
            i for i, c in enumerate(cases) if set(c["methods"][name]["status"]) != {"optimal"}
        ]
        if failed:
            ax.plot([sizes[i] for i in failed], [seq[i] for i in failed], "kx", ms=10,
                    label=f"{name}: stopped before its criterion")
    ax.set_xlabel("variables of the centralized QP")
    ax.set_ylabel("mean time per MPC step [s]")
    ax.set_title("Scaled Barcelona networks (" + ", ".join(f"{c['scale']}x" for c in cases) + ")")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "scale_sweep.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
