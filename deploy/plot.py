"""The figures a reader of the paper compares: joint positions and mass against time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from deploy.simulate import SETTLE_BAND, SimulationResult


def plot_result(result: SimulationResult, path: Path) -> None:
    """Write a PNG: per-joint measured / EKF / SMO / desired positions, then mass vs time."""
    trace = result.trace
    t = np.array(trace.t)
    q_meas, q_ekf, q_smo = np.array(trace.q_measured), np.array(trace.q_ekf), np.array(trace.q_smo)
    q_des = np.array(trace.q_desired)
    n = q_meas.shape[1]
    cols = 2
    rows = (n + 1) // cols + 1
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.2 * rows), sharex=True)
    flat = axes.ravel()
    for j in range(n):
        ax = flat[j]
        ax.plot(t, q_meas[:, j], color="0.7", lw=0.6, label="measured")
        ax.plot(t, q_smo[:, j], color="tab:orange", lw=0.6, label="SMO")
        ax.plot(t, q_ekf[:, j], color="tab:blue", lw=1.0, label="EKF")
        ax.plot(t, q_des[:, j], color="k", lw=0.8, ls="--", label="desired")
        ax.set_ylabel(f"q{j + 1} [rad]")
        ax.tick_params(labelbottom=True)
        if j == 0:
            ax.legend(fontsize=7, ncol=4, loc="best")
    for ax in flat[n:-cols]:
        ax.set_visible(False)
    gs = flat[-cols].get_gridspec()
    for ax in flat[-cols:]:
        ax.remove()
    mass_ax = fig.add_subplot(gs[-1, :], sharex=flat[0])
    true_mass = result.config.mass_kg
    mass = np.array(trace.mass)
    std = np.array(trace.std)
    finite = np.isfinite(std)
    mass_ax.plot(t, mass, color="tab:green", lw=1.0, label=f"estimate ({result.config.estimator.method})")
    mass_ax.fill_between(t, np.where(finite, mass - 2 * std, np.nan), np.where(finite, mass + 2 * std, np.nan),
                         color="tab:green", alpha=0.2, label="±2σ")
    mass_ax.axhline(true_mass, color="k", lw=0.8, label="true mass")
    if true_mass > 0:
        mass_ax.axhspan(true_mass * (1 - SETTLE_BAND), true_mass * (1 + SETTLE_BAND), color="0.85", zorder=0)
    stop = result.summary.get("stop_time_s")
    if isinstance(stop, float):
        mass_ax.axvline(stop, color="tab:red", lw=0.8, ls=":", label="arm at rest")
    finite_mass = mass[np.isfinite(mass)]
    if finite_mass.size:
        top = max(2.0 * true_mass, float(np.percentile(finite_mass, 99)) * 1.1, 0.05)
        mass_ax.set_ylim(min(0.0, float(np.percentile(finite_mass, 1))), top)
    mass_ax.set_xlabel("time [s]")
    mass_ax.set_ylabel("mass [kg]")
    mass_ax.legend(fontsize=7, ncol=5, loc="lower right")
    fig.suptitle(f"armscale simulate: {result.profile.name}, {true_mass} kg, method {result.config.estimator.method}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
