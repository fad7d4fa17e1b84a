"""``report.png``: the map with the true, estimated and odometry paths, the error over time with the
filter's own 3-sigma bounds, and NEES with its chi-square bound."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from duckiesim import outputs, se2
from duckiesim.metrics import NEES_BOUND_99, trajectory_errors


def write_report(path: Path, setup, log) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stamps = np.array(log.stamps)
    true = np.array(log.map_T_base)
    odometry = setup.odometry_in_map(log)
    has_estimate = log.has_estimates
    figure = plt.figure(figsize=(13, 7.5), dpi=100)
    grid = figure.add_gridspec(3, 2, width_ratios=[1.25, 1])
    ax_map = figure.add_subplot(grid[:, 0])
    for obstacle in setup.world.obstacles:
        if obstacle.kind == "box":
            ax_map.add_patch(plt.Polygon(obstacle.polygon(), color="0.55"))
        else:
            ax_map.add_patch(plt.Circle(obstacle.center_xy, obstacle.half_size_xy[0], color="0.55"))
    map_points = setup.localizer.drawables().map_points if setup.localizer is not None else None
    if map_points is not None:
        ax_map.plot(map_points[:, 0], map_points[:, 1], ",", color="tab:blue", alpha=0.5)
    ax_map.plot(true[:, 0], true[:, 1], "-", color="tab:green", lw=1.5, label="true")
    ax_map.plot(odometry[:, 0], odometry[:, 1], "--", color="0.4", lw=1, label="odometry")
    if has_estimate:
        estimate = np.array(log.estimates)
        ax_map.plot(estimate[:, 0], estimate[:, 1], "-", color="tab:red", lw=1, label="estimate")
    ax_map.plot(*true[0, :2], "o", color="tab:green")
    ax_map.set_aspect("equal")
    ax_map.set_title(f"{setup.world.name}: {setup.config.trajectory}, localizer {setup.localizer_name}, "
                     f"seed {setup.config.seed}")
    ax_map.set_xlabel("x [m]")
    ax_map.set_ylabel("y [m]")
    ax_map.legend(loc="upper right")
    ax_pos = figure.add_subplot(grid[0, 1])
    ax_yaw = figure.add_subplot(grid[1, 1], sharex=ax_pos)
    ax_nees = figure.add_subplot(grid[2, 1], sharex=ax_pos)
    if has_estimate:
        covariances = np.array(log.covariances)
        errors = trajectory_errors(true, estimate, covariances)
        delta = estimate[:, :2] - true[:, :2]
        for axis, label, color in ((0, "x", "tab:blue"), (1, "y", "tab:orange")):
            ax_pos.plot(stamps, 100 * delta[:, axis], color=color, lw=0.8, label=f"{label} error")
            bound = 300 * np.sqrt(covariances[:, axis, axis])
            ax_pos.fill_between(stamps, -bound, bound, color=color, alpha=0.15, label=f"{label} 3 sigma")
        ax_pos.plot(stamps, 100 * errors.position_error_m, color="k", lw=0.8, label="|position error|")
        ax_pos.set_ylim(-5 * max(1.0, np.percentile(100 * errors.position_error_m, 95)),
                        5 * max(1.0, np.percentile(100 * errors.position_error_m, 95)))
        ax_yaw.plot(stamps, np.degrees(errors.yaw_error_rad), color="tab:purple", lw=0.8, label="yaw error")
        yaw_bound = 3 * np.degrees(np.sqrt(covariances[:, 2, 2]))
        ax_yaw.fill_between(stamps, -yaw_bound, yaw_bound, color="tab:purple", alpha=0.15, label="3 sigma")
        yaw_scale = 5 * max(0.2, np.percentile(np.abs(np.degrees(errors.yaw_error_rad)), 95))
        ax_yaw.set_ylim(-yaw_scale, yaw_scale)
        ax_nees.semilogy(stamps, np.maximum(errors.nees, 1e-3), color="tab:red", lw=0.6, label="NEES")
        ax_nees.axhline(NEES_BOUND_99, color="k", ls="--", lw=1, label="chi2 99% (3 DoF)")
        corrected = np.array(log.corrected, dtype=bool)
        if (~corrected).any():
            ax_nees.plot(stamps[~corrected], np.full((~corrected).sum(), 1e-3), "|", color="0.3",
                         label="no correction")
    else:
        odom_error = odometry[:, :2] - true[:, :2]
        ax_pos.plot(stamps, 100 * np.hypot(*odom_error.T), color="0.4", label="odometry position error")
        yaw_error = se2.wrap_angle(odometry[:, 2] - true[:, 2])
        ax_yaw.plot(stamps, np.degrees(yaw_error), color="0.4", label="odometry yaw error")
        ax_nees.text(0.5, 0.5, "no localizer in this run", ha="center", va="center", transform=ax_nees.transAxes)
    ax_pos.set_ylabel("position [cm]")
    ax_yaw.set_ylabel("yaw [deg]")
    ax_nees.set_ylabel("NEES")
    ax_nees.set_xlabel("simulated time [s]")
    for axis in (ax_pos, ax_yaw, ax_nees):
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="upper right", fontsize=7, ncol=3)
    _save(figure, path)


HEALTH_COLORS = {"tracking": "tab:green", "uncertain": "tab:orange", "lost": "tab:red"}


def write_replay_report(path: Path, setup, log, metrics: dict) -> None:
    """A replay's ``report.png``: the map with the reference, estimated and odometry paths; the
    position and yaw errors against the reference with the filter's 3-sigma bounds (the reference's
    own uncertainty added); the NEES; the health over the log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stamps = np.array(log.stamps)
    time_s = stamps - stamps[0]
    estimate, covariances = np.array(log.estimates), np.array(log.covariances)
    reference = np.array(log.map_T_base)
    scored = setup.scored()[:len(stamps)]
    health = np.array(log.health)
    grid = setup.localization_map.grid
    figure = plt.figure(figsize=(14, 8), dpi=100)
    layout = figure.add_gridspec(4, 2, width_ratios=[1.3, 1], height_ratios=[3, 3, 3, 1])
    ax_map = figure.add_subplot(layout[:, 0])
    shade = np.where(grid.occupied, 0.1, np.where(grid.free, 1.0, 0.8))
    x0, y0, _ = grid.origin
    ax_map.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", interpolation="nearest",
                  extent=(x0, x0 + grid.width_m, y0, y0 + grid.height_m))
    odometry = setup.odometry_in_map()[:len(stamps)]
    ax_map.plot(odometry[:, 0], odometry[:, 1], "--", color="0.5", lw=0.7, label="odometry")
    have = np.isfinite(reference[:, 0])
    if have.any():
        ax_map.plot(reference[have, 0], reference[have, 1], ".-", color="tab:green", lw=1.2, ms=2, label="reference")
    ax_map.plot(estimate[:, 0], estimate[:, 1], "-", color="tab:red", lw=0.8, label="estimate")
    ax_map.set_xlim(x0, x0 + grid.width_m)
    ax_map.set_ylim(y0, y0 + grid.height_m)
    ax_map.set_aspect("equal")
    ax_map.set_title(f"{Path(str(setup.log.source)).name}: localizer {setup.localizer_name}, "
                     f"{len(stamps)} scans, seed {setup.config.seed}", fontsize=9)
    ax_map.set_xlabel("x [m]")
    ax_map.set_ylabel("y [m]")
    ax_map.legend(loc="upper right", fontsize=8)
    ax_pos = figure.add_subplot(layout[0, 1])
    ax_yaw = figure.add_subplot(layout[1, 1], sharex=ax_pos)
    ax_nees = figure.add_subplot(layout[2, 1], sharex=ax_pos)
    ax_health = figure.add_subplot(layout[3, 1], sharex=ax_pos)
    if scored.any():
        from duckiesim.replay import reference_covariance

        t = time_s[scored]
        total = covariances[scored] + reference_covariance(setup.options)
        errors = trajectory_errors(reference[scored], estimate[scored], total)
        position_cm = 100 * errors.position_error_m
        ax_pos.plot(t, position_cm, ".-", color="k", lw=0.6, ms=2, label="|position error|")
        ax_pos.fill_between(t, 0, 300 * np.sqrt(np.maximum(total[:, 0, 0], total[:, 1, 1])), color="tab:blue",
                            alpha=0.15, label="3 sigma (larger axis)")
        ax_pos.set_ylim(0, 3 * max(1.0, np.percentile(position_cm, 95)))
        ax_yaw.plot(t, np.degrees(errors.yaw_error_rad), ".-", color="tab:purple", lw=0.6, ms=2, label="yaw error")
        bound = 3 * np.degrees(np.sqrt(total[:, 2, 2]))
        ax_yaw.fill_between(t, -bound, bound, color="tab:purple", alpha=0.15, label="3 sigma")
        scale = 3 * max(0.2, np.percentile(np.abs(np.degrees(errors.yaw_error_rad)), 95))
        ax_yaw.set_ylim(-scale, scale)
        ax_nees.semilogy(t, np.maximum(errors.nees, 1e-3), ".", color="tab:red", ms=2, label="NEES")
        ax_nees.axhline(NEES_BOUND_99, color="k", ls="--", lw=1, label="chi2 99% (3 DoF)")
        ax_pos.set_title(f"against the reference at {int(scored.sum())} scans: median "
                         f"{100 * metrics.get('ate_median_m', np.nan):.1f} cm, RMSE "
                         f"{100 * metrics.get('ate_rmse_m', np.nan):.1f} cm", fontsize=9)
    else:
        ax_pos.text(0.5, 0.5, "no reference poses to score against", ha="center", va="center",
                    transform=ax_pos.transAxes)
    for number, state in enumerate(("tracking", "uncertain", "lost")):
        at = health == state
        ax_health.plot(time_s[at], np.full(at.sum(), number), "|", color=HEALTH_COLORS[state], ms=8)
    ax_health.set_yticks([0, 1, 2], ["tracking", "uncertain", "lost"], fontsize=7)
    ax_health.set_ylim(-0.5, 2.5)
    ax_pos.set_ylabel("position [cm]")
    ax_yaw.set_ylabel("yaw [deg]")
    ax_nees.set_ylabel("NEES")
    ax_health.set_xlabel("log time since the first scan [s]")
    for axis in (ax_pos, ax_yaw, ax_nees, ax_health):
        axis.grid(alpha=0.3)
    for axis in (ax_pos, ax_yaw, ax_nees):
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="upper right", fontsize=7, ncol=2)
    _save(figure, path)


def _save(figure, path: Path) -> None:
    """The figure as a PNG written whole (no software stamp: the same run, the same bytes)."""
    import io

    import matplotlib.pyplot as plt

    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(figure)
    outputs.atomic_write_bytes(path, buffer.getvalue())


def write_sweep_plot(path: Path, summary: dict) -> None:
    """``summary.png`` of a sweep: one column per swept key, one row per plotted metric; each
    variant (localizer) its own series, side by side: the mean over every run at that value of
    the key (the other keys and the seeds pooled) with its 95% confidence interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from duckiesim.sweep import mean_std_ci95

    sweep, rows = summary["sweep"], summary["runs"]
    keys, metrics = sweep["keys"], [m for m in sweep["plot"] if any(m in row for row in rows)]
    variants = list(dict.fromkeys(row["base_variant"] for row in rows))
    figure, axes = plt.subplots(max(1, len(metrics)), len(keys), figsize=(4.2 * len(keys), 3.2 * max(1, len(metrics))),
                                dpi=100, squeeze=False)
    for column, key in enumerate(keys):
        values = list(dict.fromkeys(_hashable(row["sweep"][key]) for row in rows))
        numeric = all(_number(v) is not None for v in values)  # "0.01" too: robot_args are text
        if numeric:
            values.sort(key=_number)
        for row_index, metric in enumerate(metrics):
            axis = axes[row_index][column]
            for number, variant in enumerate(variants):
                chosen = [row for row in rows if row["base_variant"] == variant]
                if numeric and len(values) > MAX_POOLED_VALUES:  # random draws: every run a point
                    xs = [_number(row["sweep"][key]) for row in chosen if isinstance(row.get(metric), (int, float))]
                    ys = [row[metric] for row in chosen if isinstance(row.get(metric), (int, float))]
                    axis.plot(xs, ys, "o", ms=4, alpha=0.7, label=variant)
                    continue
                stats = [mean_std_ci95(row.get(metric) for row in chosen if _hashable(row["sweep"][key]) == value)
                         for value in values]
                offset = (number - (len(variants) - 1) / 2) * 0.08
                xs = ([_number(v) for v in values] if numeric else np.arange(len(values)) + offset)
                kept = [(x, s) for x, s in zip(xs, stats) if s["mean"] is not None]
                if not kept:
                    continue
                axis.errorbar([x for x, _ in kept], [s["mean"] for _, s in kept],
                              yerr=[s["ci95"] or 0.0 for _, s in kept], marker="o", ms=4, capsize=3, label=variant)
            if not numeric:
                axis.set_xticks(np.arange(len(values)), [_label(v) for v in values], rotation=20)
            elif min(_number(v) for v in values) > 0 and max(_number(v) for v in values) > 30 * min(
                    _number(v) for v in values):
                axis.set_xscale("log")  # values over decades (a log_uniform draw, a 0.001-0.1 grid)
            axis.set_xlabel(key)
            axis.set_ylabel(metric)
            axis.grid(alpha=0.3)
            if row_index == 0 and column == 0 and len(variants) > 1:
                axis.legend(fontsize=8)
    figure.suptitle(f"{summary['scenario']}: {sweep['mode']} sweep, mean and 95% confidence interval over runs")
    _save(figure, path)


MAX_POOLED_VALUES = 12  # more distinct values of a key (random draws) are drawn run by run


def _label(value) -> str:
    if isinstance(value, tuple):
        return "+".join(str(v) for v in value) or "(none)"
    return str(value)


def _hashable(value):
    return tuple(value) if isinstance(value, list) else value


def _number(value) -> float | None:
    """A swept value as a number if it is one (or text that reads as one), else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None
