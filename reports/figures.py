"""The report figures, drawn with matplotlib's object API on the Agg canvas (no display,
no pyplot global state). Every function takes plain arrays and returns a Figure; axis
labels carry units (mm, rad; whitened residuals in standard deviations).

Arrays over poses have the pose axis first.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from scipy import stats

DPI = 110
MANY = 120  # poses above which per-pose bars become points
ML, PAPER = "#1f77b4", "#d62728"


def new_figure(width: float = 8.0, height: float = 4.5, **kw) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained", **kw)
    FigureCanvasAgg(fig)
    return fig


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _pose_ticks(ax, labels: Sequence[str]) -> None:
    K = len(labels)
    step = max(1, int(np.ceil(K / 30)))
    ticks = np.arange(0, K, step)
    ax.set_xticks(ticks, [str(labels[i]) for i in ticks], rotation=90 if K > 12 else 0, fontsize=8)


def estimates(
    names: Sequence[str], delta: np.ndarray, half_ci: np.ndarray, units: Sequence[str]
) -> Figure:
    """Estimate minus nominal with its 95% interval, one row per free parameter."""
    fig = new_figure(8, 0.9 + 0.32 * len(names))
    ax = fig.add_subplot()
    y = np.arange(len(names))[::-1]
    ax.errorbar(delta, y, xerr=half_ci, fmt="o", color=ML, ecolor="k", capsize=3, ms=4)
    ax.axvline(0.0, color="0.5", lw=0.8)
    ax.set_yticks(y, [f"{n} [{u}]" for n, u in zip(names, units, strict=True)])
    ax.set_xlabel("estimate - nominal [parameter unit] (bars: 95% confidence interval)")
    ax.set_title("Calibrated deviations from nominal")
    ax.grid(axis="x", alpha=0.3)
    return fig


def correlation(
    names: Sequence[str], corr: np.ndarray, title: str = "Correlation of the estimates"
) -> Figure:
    """Heatmap of a correlation matrix, values written in the cells."""
    n = len(names)
    size = 2.5 + 0.5 * n
    fig = new_figure(size + 1.2, size)
    ax = fig.add_subplot()
    im = ax.imshow(corr, cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(n), names, rotation=45, ha="right")
    ax.set_yticks(range(n), names)
    if n <= 16:
        for i in range(n):
            for j in range(n):
                ax.text(
                    j,
                    i,
                    f"{corr[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if abs(corr[i, j]) > 0.6 else "k",
                )
    fig.colorbar(im, ax=ax, shrink=0.8, label="correlation coefficient [-]")
    ax.set_title(title)
    return fig


def singular_values(
    s: np.ndarray, rank_threshold: float, weak_threshold: float, scaling: str
) -> Figure:
    """Singular-value spectrum of the scaled identification matrix with both thresholds.

    Exact zeros cannot sit on a log axis: they are drawn at the bottom edge as open marks."""
    s = np.asarray(s, float)
    i = np.arange(1, len(s) + 1)
    positive = s[s > 0]
    floor = min(positive.min() if len(positive) else 1.0, rank_threshold or 1.0) / 10
    shown = np.where(s > 0, s, floor)
    null = s <= rank_threshold
    weak = ~null & (s < weak_threshold)
    good = ~null & ~weak
    fig = new_figure(8, 4.2)
    ax = fig.add_subplot()
    ax.semilogy(i, shown, color="0.6", lw=0.8, zorder=1)
    ax.scatter(i[good], shown[good], color=ML, label="identifiable", zorder=3)
    ax.scatter(i[weak], shown[weak], color="#ff7f0e", label="weak", zorder=3)
    ax.scatter(
        i[null], shown[null], facecolor="w", edgecolor=PAPER, label="not identifiable", zorder=3
    )
    if rank_threshold > 0:
        ax.axhline(
            rank_threshold,
            color=PAPER,
            ls="--",
            lw=1,
            label=f"rank threshold {rank_threshold:.2g} (numerically zero)",
        )
    ax.axhline(
        weak_threshold,
        color="#ff7f0e",
        ls=":",
        lw=1.2,
        label=f"weak threshold {weak_threshold:g} (data no better than the prior scale)",
    )
    unit = "1 / tolerance" if scaling == "tolerance" else "1 / parameter unit"
    ax.set_xlabel("index i (largest first)")
    ax.set_ylabel(f"singular value of J [{unit}]")
    ax.set_xticks(i)
    ax.set_title(f"Singular values of the whitened, {scaling}-scaled identification matrix")
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    return fig


def residuals(
    pose: Sequence[str],
    whitened: np.ndarray,
    reading_names: Sequence[str],
    pose_chi2: np.ndarray,
    expected_mean: float,
    redundancy: int,
) -> Figure:
    """Whitened residuals per pose and reading, and each pose's chi-square against the mean
    expected per pose (dof / K) and the 95% point of chi-square with r (redundancy) dof."""
    K = len(pose)
    x = np.arange(K)
    fig = new_figure(9, 6.5)
    ax, bx = fig.subplots(2, 1, sharex=True)
    width = 0.8 / max(whitened.shape[1], 1)
    for j, name in enumerate(reading_names):
        if K <= MANY:
            ax.bar(x - 0.4 + (j + 0.5) * width, whitened[:, j], width, label=name)
        else:
            ax.plot(x, whitened[:, j], ".", ms=2, label=name)
    for v in (-2, 2):
        ax.axhline(v, color="0.4", ls=":", lw=0.8)
    ax.set_ylabel("whitened residual [std]")
    ax.set_title("Per-pose whitened residuals W Δq_k (dotted: ±2 std)")
    ax.legend(ncol=len(reading_names), fontsize=8, loc="upper right", markerscale=4)
    ax.grid(axis="y", alpha=0.3)
    if K <= MANY:
        bx.bar(x, pose_chi2, color="0.45")
    else:
        bx.plot(x, pose_chi2, ".", ms=2, color="0.35")
    bx.axhline(
        expected_mean,
        color=ML,
        lw=1.2,
        label=f"expected mean per pose (dof / K = {expected_mean:.2f})",
    )
    q95 = stats.chi2.ppf(0.95, redundancy) if redundancy > 0 else np.nan
    if np.isfinite(q95):
        bx.axhline(
            q95,
            color=PAPER,
            ls="--",
            lw=1,
            label=f"95% point of chi-square({redundancy}) = {q95:.2f}",
        )
    bx.set_ylabel("pose chi-square [-]")
    bx.set_xlabel("pose")
    bx.legend(fontsize=8, loc="upper right")
    bx.grid(axis="y", alpha=0.3)
    _pose_ticks(bx, pose)
    return fig


def weights(pose: Sequence[str], w: np.ndarray, loss: str | None = None) -> Figure:
    """Robust per-pose weights (1 = full weight); poses under 0.5 are marked."""
    fig = new_figure(9, 3.4)
    ax = fig.add_subplot()
    x = np.arange(len(pose))
    colour = np.where(np.asarray(w) < 0.5, PAPER, ML)
    if len(pose) <= MANY:
        ax.bar(x, w, color=colour)
    else:
        ax.scatter(x, w, c=colour, s=3)
    ax.axhline(0.5, color="0.4", ls=":", lw=1, label="half weight")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("robust weight [-]")
    ax.set_xlabel("pose")
    ax.set_title("Robust weights per pose" + (f" ({loss} loss)" if loss else ""))
    ax.legend(fontsize=8, loc="lower right")
    _pose_ticks(ax, pose)
    return fig


def pose_layout(
    q_a: np.ndarray,
    actuator_labels: Sequence[str],
    tool: np.ndarray | None,
    tool_labels: Sequence[str] = ("x [mm]", "y [mm]", "z [mm]"),
    ranges: np.ndarray | None = None,
    title: str = "Pose layout in actuator space",
    weight: np.ndarray | None = None,
) -> Figure:
    """Settings in actuator space (numbered in pose order) and, when given, the tool-point
    path in W (x against y, coloured by z for a 3-D tool point)."""
    panels = 2 if tool is not None else 1
    fig = new_figure(5.2 * panels + 0.6, 4.8)
    axs = np.atleast_1d(fig.subplots(1, panels))
    ax = axs[0]
    K = len(q_a)
    if q_a.shape[1] >= 2:
        if ranges is not None:
            (x0, x1), (y0, y1) = ranges[0], ranges[1]
            ax.add_patch(
                Rectangle(
                    (x0, y0),
                    x1 - x0,
                    y1 - y0,
                    fill=False,
                    ls="--",
                    ec="0.6",
                    label="reference actuator ranges",
                )
            )
        ax.plot(q_a[:, 0], q_a[:, 1], color="0.75", lw=0.8, zorder=1)
        size = 30 if weight is None else 20 + 400 * np.asarray(weight) / max(np.max(weight), 1e-300)
        ax.scatter(
            q_a[:, 0],
            q_a[:, 1],
            s=size,
            c=np.arange(K),
            cmap="viridis",
            zorder=2,
            edgecolor="k",
            lw=0.4,
        )
        if K <= 60:
            for k in range(K):
                ax.annotate(
                    str(k + 1),
                    (q_a[k, 0], q_a[k, 1]),
                    xytext=(3, 3),
                    textcoords="offset points",
                    fontsize=7,
                )
        ax.set_xlabel(actuator_labels[0])
        ax.set_ylabel(actuator_labels[1])
        if ranges is not None:
            ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0, -0.12))
    else:
        ax.plot(np.arange(1, K + 1), q_a[:, 0], "o-", color=ML)
        ax.set_xlabel("pose")
        ax.set_ylabel(actuator_labels[0])
    ax.set_title(
        title + (" (marker size: design weight)" if weight is not None else ""), fontsize=10
    )
    ax.grid(alpha=0.3)
    if tool is not None:
        bx = axs[1]
        bx.plot(tool[:, 0], tool[:, 1], color="0.6", lw=0.8, zorder=1)
        colour = tool[:, 2] if tool.shape[1] > 2 else np.arange(K)
        sc = bx.scatter(
            tool[:, 0], tool[:, 1], c=colour, cmap="plasma", s=25, zorder=2, edgecolor="k", lw=0.3
        )
        fig.colorbar(sc, ax=bx, label=tool_labels[2] if tool.shape[1] > 2 else "pose")
        bx.plot(
            tool[0, 0], tool[0, 1], marker="s", ms=9, mfc="none", mec="k", ls="", label="first pose"
        )
        bx.set_xlabel(tool_labels[0])
        bx.set_ylabel(tool_labels[1])
        bx.set_aspect("equal", adjustable="datalim")
        bx.set_title("Tool-point path in pose order", fontsize=10)
        bx.legend(fontsize=8, loc="best")
        bx.grid(alpha=0.3)
    return fig


def std_map(
    axes: tuple[np.ndarray, np.ndarray],
    norm: np.ndarray,
    actuator_labels: Sequence[str],
    poses: np.ndarray | None = None,
    what: str = "tool point",
) -> Figure:
    """Heatmap of the predicted tool-point std norm [mm] over two actuators, poses on top."""
    fig = new_figure(7.2, 5.6)
    ax = fig.add_subplot()
    finite = norm[np.isfinite(norm) & (norm > 0)]
    lognorm = len(finite) and finite.max() / finite.min() > 30
    mesh = ax.pcolormesh(
        axes[0],
        axes[1],
        norm,
        shading="auto",
        cmap="viridis",
        norm=LogNorm(finite.min(), finite.max()) if lognorm else None,
    )
    cb = fig.colorbar(mesh, ax=ax)
    cb.set_label(f"predicted {what} position std, norm of x, y, z [mm]")
    cb.formatter.set_powerlimits((-2, 3))
    if len(finite):
        levels = np.quantile(finite, [0.25, 0.5, 0.75])
        if np.all(np.diff(levels) > 0):
            cs = ax.contour(axes[0], axes[1], norm, levels=levels, colors="w", linewidths=0.7)
            ax.clabel(cs, fmt=lambda v: f"{v:.2e}", fontsize=7)
    if poses is not None and len(poses):
        ax.scatter(
            poses[:, 0], poses[:, 1], s=28, c="w", edgecolor="k", lw=0.8, label="calibration poses"
        )
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0, -0.1))
    ax.set_xlabel(actuator_labels[0])
    ax.set_ylabel(actuator_labels[1])
    ax.set_title(f"Predicted {what} std after calibration over the workspace")
    return fig


def history(
    n: np.ndarray,
    estimate: np.ndarray,
    std: np.ndarray,
    names: Sequence[str],
    units: Sequence[str],
    final: np.ndarray | None = None,
) -> Figure:
    """Online estimate +- 1 std of each parameter against the number of poses so far.

    Each panel shows the estimate relative to a reference value written in its title (the
    final estimate when given, else the last one), so the ticks stay readable at any scale."""
    P = len(names)
    cols = min(3, P)
    rows = int(np.ceil(P / cols))
    fig = new_figure(4.0 * cols, 2.5 * rows + 0.5)
    axs = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    ref = estimate[-1] if final is None else np.asarray(final, float)
    for j, ax in enumerate(axs):
        if j >= P:
            ax.set_visible(False)
            continue
        e, s = estimate[:, j] - ref[j], std[:, j]
        ax.fill_between(n, e - s, e + s, color=ML, alpha=0.25, lw=0, label="± 1 std")
        ax.plot(n, e, color=ML, lw=1.2, marker="." if len(n) < 40 else None, label="estimate")
        ax.axhline(
            0.0, color="k", ls=":", lw=0.9, label="final estimate" if final is not None else "last"
        )
        ax.set_title(f"{names[j]}  (reference {ref[j]:.7g} {units[j]})", fontsize=8.5)
        ax.set_ylabel(f"estimate - reference [{units[j]}]", fontsize=7.5)
        ax.set_xlim(n.min(), n.max())
        ax.tick_params(labelsize=7)
        ax.yaxis.get_major_formatter().set_powerlimits((-3, 4))
        ax.grid(alpha=0.3)
        ax.set_xlabel("poses so far", fontsize=8)
    axs[0].legend(fontsize=7, loc="best")
    fig.suptitle("Online calibration: estimate ± 1 std against pose count")
    return fig


def versus_level(
    levels: np.ndarray,
    series: dict[str, dict[str, np.ndarray]],
    panels: Sequence[tuple[str, str, tuple[np.ndarray, np.ndarray] | float | None]],
    title: str,
) -> Figure:
    """Small multiples of study metrics against the noise level (log x axis).

    ``series[label][metric]`` is one curve per label (e.g. per form); each panel is
    (metric, y label, reference), the reference a band (lower, upper) per level or a line."""
    cols = 2
    rows = int(np.ceil(len(panels) / cols))
    fig = new_figure(10, 3.3 * rows + 0.5)
    axs = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    colours = [ML, PAPER, "#2ca02c", "#9467bd"]
    for ax, (metric, ylabel, ref) in zip(axs, panels, strict=False):
        if isinstance(ref, tuple):
            ax.fill_between(levels, ref[0], ref[1], color="0.85", label="95% band (consistent)")
        elif ref is not None:
            ax.axhline(ref, color="0.4", ls=":", lw=1, label=f"ideal {ref:g}")
        for c, (label, data) in zip(colours, series.items(), strict=False):
            ax.plot(levels, data[metric], "o-", color=c, label=label)
        ax.set_xscale("log")
        values = np.concatenate([np.ravel(d[metric]) for d in series.values()])
        values = values[np.isfinite(values) & (values > 0)]
        if len(values) and values.max() / values.min() > 30:
            ax.set_yscale("log")
        ax.set_xlabel("noise level [× reference sigma_a, sigma_s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    for ax in axs[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(title)
    return fig


def per_parameter(
    names: Sequence[str],
    values: dict[str, np.ndarray],
    ylabel: str,
    ref: float | None,
    title: str,
    band: float | None = None,
) -> Figure:
    """Grouped markers of one metric per parameter, one group member per label."""
    fig = new_figure(9, 3.8)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    labels = list(values)
    offset = np.linspace(-0.3, 0.3, len(labels)) if len(labels) > 1 else np.zeros(1)
    cmap = [ML, PAPER, "#2ca02c", "#9467bd", "#8c564b", "#17becf", "#bcbd22", "#7f7f7f"]
    for k, label in enumerate(labels):
        ax.plot(x + offset[k], values[label], "o", ms=5, color=cmap[k % len(cmap)], label=label)
    if band is not None and ref is not None:
        ax.axhspan(ref - band, ref + band, color="0.88", label=f"± {band:.2g} (sampling spread)")
    if ref is not None:
        ax.axhline(ref, color="0.3", ls=":", lw=1)
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(4, len(labels) + 1), loc="best")
    return fig


def histogram_vs_chi2(samples: dict[str, np.ndarray], dof: int, xlabel: str, title: str) -> Figure:
    """Histograms of per-trial statistics against the chi-square(dof) density."""
    fig = new_figure(8, 4)
    ax = fig.add_subplot()
    finite = [s[np.isfinite(s)] for s in samples.values()]
    hi = max(stats.chi2.ppf(0.999, dof), *(np.quantile(s, 0.99) for s in finite if len(s)))
    bins = np.linspace(0, hi, 40)
    for c, (label, s) in zip([ML, PAPER, "#2ca02c"], samples.items(), strict=False):
        ax.hist(
            np.clip(s[np.isfinite(s)], 0, hi),
            bins=bins,
            density=True,
            alpha=0.45,
            color=c,
            label=label,
        )
    x = np.linspace(0, hi, 300)
    ax.plot(x, stats.chi2.pdf(x, dof), "k-", lw=1.2, label=f"chi-square({dof}) density")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density [-]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def heldout(
    pose: Sequence[str],
    error_norm: np.ndarray,
    nominal_norm: np.ndarray,
    mahalanobis2: np.ndarray,
    threshold: float,
    unit: str,
) -> Figure:
    """Held-out poses: error norm with the calibrated and the nominal geometry (log scale),
    and each pose's e^T C^-1 e against its 95% threshold."""
    fig = new_figure(9, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True)
    x = np.arange(len(pose))
    top.semilogy(x, nominal_norm, "s", color="0.55", ms=4, label="nominal geometry")
    top.semilogy(x, error_norm, "o", color=ML, ms=4, label="calibrated geometry")
    top.set_ylabel(f"|measured - predicted| [{unit}]")
    top.set_title("Held-out prediction errors per pose")
    top.legend(fontsize=8)
    top.grid(alpha=0.3)
    out = np.asarray(mahalanobis2) > threshold
    bottom.scatter(x[~out], mahalanobis2[~out], color=ML, s=14, label="inside 95% region")
    bottom.scatter(x[out], mahalanobis2[out], color=PAPER, s=14, label="outside")
    bottom.axhline(threshold, color="0.3", ls=":", label=f"95% threshold {threshold:.2f}")
    bottom.set_yscale("log")
    bottom.set_ylabel("e_k^T C_k^-1 e_k [-]")
    bottom.set_xlabel("held-out pose")
    bottom.legend(fontsize=8)
    bottom.grid(alpha=0.3)
    _pose_ticks(bottom, pose)
    return fig


def candidates(names: Sequence[str], d_bic: np.ndarray, d_aic: np.ndarray, cv_rmse, unit) -> Figure:
    """Model selection: BIC and AIC above the best candidate, and cross-validated RMSE."""
    fig = new_figure(9, 0.9 + 0.45 * len(names) + 1.2)
    left, right = fig.subplots(1, 2, sharey=True)
    y = np.arange(len(names))[::-1]
    h = 0.38
    left.barh(y + h / 2, np.maximum(d_bic, 0) + 1e-3, h, color=ML, label="BIC - min")
    left.barh(y - h / 2, np.maximum(d_aic, 0) + 1e-3, h, color="0.6", label="AIC - min")
    left.set_xscale("symlog", linthresh=1.0)
    left.axvline(10.0, color=PAPER, ls=":", lw=1, label="10: very strong evidence")
    left.set_yticks(y, list(names))
    left.set_xlabel("difference to the best candidate [-]")
    left.legend(fontsize=8)
    left.grid(axis="x", alpha=0.3)
    right.barh(y, cv_rmse, color=ML)
    right.ticklabel_format(axis="x", style="sci", scilimits=(-3, 3))
    right.set_xlabel(f"cross-validated RMSE [{unit}]")
    right.grid(axis="x", alpha=0.3)
    fig.suptitle("Candidate parameter sets")
    return fig
