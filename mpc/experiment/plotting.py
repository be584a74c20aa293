"""The paper's figures: Fig. 4 (closed loops) and Fig. 5 (ESN residual prediction), and the harness's own.

Figures are made as :class:`matplotlib.figure.Figure` objects, without pyplot, so that
importing this module selects no backend and sets no process state.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..loop import reference_rows
from ..qp.settings import bound

COLORS = {"nominal": "tab:blue", "compensated": "tab:orange", "oracle": "tab:green", "phase1": "tab:gray"}


def fig4(trajs: dict, dt: float, state_names=None, input_names=None, title: str = "", output_names=None,
         reference=None, bounds: dict | None = None) -> Figure:
    """Every state and every input over time, one panel each, a line per controller
    (``trajs``: name -> :class:`~mpc.Trajectory`); labelled with the scenario's names. A last
    panel shows the trust weights of the controllers that have them, one line per residual
    output (labelled ``output_names``, by default ``output i``). ``reference`` (``(n_x,)`` or
    ``(T, n_x)``, held after its end) is drawn dashed in the state panels, and ``bounds``
    (``x_min``, ``x_max``, ``u_min``, ``u_max``: each ``None``, one number or one per channel;
    infinite ones are left out) dotted in their panels."""
    first = next(iter(trajs.values()))
    nx, nu = first.x.shape[1], first.u.shape[1]
    state_names = list(state_names or [f"x{i}" for i in range(nx)])
    input_names = list(input_names or [f"u{i}" for i in range(nu)])
    trusted = {n: tr for n, tr in trajs.items() if tr.trust is not None and len(tr.trust)}
    rows = nx + nu + bool(trusted)
    fig = Figure(figsize=(8, 2.2 * rows + 1))
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    for name, tr in trusted.items():
        t = np.arange(len(tr.trust)) * dt
        for i in range(tr.trust.shape[1]):
            axes[-1].step(t, tr.trust[:, i], where="post", color=COLORS.get(name), alpha=1.0 - 0.5 * i / tr.trust.shape[1],
                          label=f"{name}: " + (output_names[i] if output_names is not None else f"output {i}"))
    if trusted:
        axes[-1].set_ylabel("trust weight")
        axes[-1].set_ylim(-0.05, 1.05)
        axes[-1].grid(alpha=0.3)
        axes[-1].legend(fontsize=7)
    for name, tr in trajs.items():
        t = np.arange(len(tr.x)) * dt
        cost = "diverged" if tr.diverged else f"cost {tr.cost:.1f}"
        kw = dict(color=COLORS.get(name), label=f"{name} ({cost})")
        for i in range(nx):
            axes[i].plot(t, tr.x[:, i], **kw)
        for j in range(nu):
            axes[nx + j].step(t[:len(tr.u)], tr.u[:, j], where="post", **kw)
    T = max(len(tr.x) for tr in trajs.values())
    if reference is not None:
        r = reference_rows(reference, T, nx)
        for i in range(nx):
            axes[i].plot(np.arange(T) * dt, r[:, i], "k--", lw=1.0, label="reference")
    for key, first_panel, n in (("x_min", 0, nx), ("x_max", 0, nx), ("u_min", nx, nu), ("u_max", nx, nu)):
        b = bound((bounds or {}).get(key), n, key)
        for i in range(n if b is not None else 0):
            if np.isfinite(b[i]):
                axes[first_panel + i].axhline(b[i], color="0.4", ls=":", lw=1.0, label="bound")
    for ax, lab in zip(axes, state_names + input_names):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "closed loop on the true plant (Fig. 4)")
    fig.tight_layout()
    return fig


def fig5(y_true: np.ndarray, y_pred: np.ndarray, split: int, washout: int, dt: float, title: str = "",
         names=None) -> Figure:
    """ESN residual prediction on the training points and the steps after them."""
    n = y_true.shape[1]
    fig = Figure(figsize=(8, 2.6 * n + 1))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)
    t = np.arange(len(y_true)) * dt
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, y_true[:, i], "k-", lw=1.5, label="true residual")
        ax.plot(t[:split], y_pred[:split, i], "--", color="tab:orange", label="ESN, training points")
        ax.plot(t[split:], y_pred[split:, i], "--", color="tab:red", label="ESN, after training")
        if washout:
            ax.axvspan(0, washout * dt, color="0.9", label="washout")
        ax.axvline(split * dt, color="0.5", lw=0.8)
        ax.set_ylabel(f"residual of {names[i]}" if names else f"residual d[{i}]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title or "ESN prediction of the residual (Fig. 5)")
    fig.tight_layout()
    return fig


def save(fig: Figure, path) -> None:
    fig.savefig(path, dpi=110)


#: :func:`test_set` draws its axis symmetric-log, linear within +-1, where a start's fraction lies below this
#: (one start at -786 flattened the others' bars to nothing).
SYMLOG_BELOW = -3.0


def test_set(test: dict, title: str = "") -> Figure:
    """Recovered fraction per unseen test state (mean and std over seeds); the axis symmetric-log
    (linear within +-1) where a start lies below :data:`SYMLOG_BELOW`."""
    states = test["states"]
    fig = Figure(figsize=(8, 3.5))
    ax = fig.subplots()
    idx = np.arange(len(states))
    val = lambda s, k: np.nan if s[k] is None else s[k]
    means = np.array([val(s, "recovered_fraction_mean") for s in states], dtype=float)
    ax.bar(idx, means, yerr=[val(s, "recovered_fraction_std") for s in states], color="tab:orange", capsize=3)
    if np.isfinite(means).any() and np.nanmin(means) < SYMLOG_BELOW:
        ax.set_yscale("symlog", linthresh=1.0)
    if test["recovered_fraction_mean"] is not None:
        ax.axhline(test["recovered_fraction_mean"], color="k", lw=1, label=f"mean {test['recovered_fraction_mean']:.3f}")
        ax.legend()
    ax.set_xticks(idx, [str(np.round(s["x0"], 2).tolist()) for s in states], rotation=30, fontsize=7)
    ax.set_ylabel("recovered fraction" + (" (symmetric log)" if ax.get_yscale() == "symlog" else ""))
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title or "unseen test states")
    fig.tight_layout()
    return fig


def episodes(records: list[dict], title: str = "") -> Figure:
    """Closed-loop cost over the training starts per episode (0 = nominal phase 1)."""
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    ep = [r["episode"] for r in records]
    ax.plot(ep, [r["cost"] for r in records], "o-", color="tab:orange")
    ax.set_xticks(ep)
    ax.set_xlabel("episode (0 = nominal MPC)")
    ax.set_ylabel("cost over the training starts")
    ax.grid(alpha=0.3)
    fig.suptitle(title or "learning over episodes")
    fig.tight_layout()
    return fig
