"""The paper's figures: Fig. 4 (closed loops) and Fig. 5 (ESN residual prediction)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

COLORS = {"nominal": "tab:blue", "compensated": "tab:orange", "oracle": "tab:green"}


def fig4(trajs: dict, dt: float, title: str = ""):
    """States and input over time for each controller; returns the figure."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for name, tr in trajs.items():
        t = np.arange(len(tr.x)) * dt
        kw = dict(color=COLORS.get(name), label=f"{name} (cost {tr.cost:.1f})")
        axes[0].plot(t, tr.x[:, 0], **kw)
        axes[1].plot(t, tr.x[:, 1], **kw)
        axes[2].step(t[:-1], tr.u[:, 0], where="post", **kw)
    for ax, lab in zip(axes, ("position s", "velocity v", "input F")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "closed loop on the true plant (Fig. 4)")
    fig.tight_layout()
    return fig


def fig5(y_true: np.ndarray, y_pred: np.ndarray, split: int, washout: int, dt: float, title: str = ""):
    """ESN residual prediction on the training points and the steps after them."""
    n = y_true.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n + 1), sharex=True, squeeze=False)
    t = np.arange(len(y_true)) * dt
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, y_true[:, i], "k-", lw=1.5, label="true residual")
        ax.plot(t[:split], y_pred[:split, i], "--", color="tab:orange", label="ESN, training points")
        ax.plot(t[split:], y_pred[split:, i], "--", color="tab:red", label="ESN, after training")
        ax.axvspan(0, washout * dt, color="0.9", label="washout")
        ax.axvline(split * dt, color="0.5", lw=0.8)
        ax.set_ylabel(f"residual d[{i}]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title or "ESN prediction of the residual (Fig. 5)")
    fig.tight_layout()
    return fig


def save(fig, path) -> None:
    fig.savefig(path, dpi=110)
    plt.close(fig)


def test_set(test: dict, title: str = ""):
    """Recovered fraction per unseen test state (mean and std over seeds)."""
    states = test["states"]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    idx = np.arange(len(states))
    ax.bar(idx, [s["recovered_fraction_mean"] for s in states], yerr=[s["recovered_fraction_std"] for s in states],
           color="tab:orange", capsize=3)
    ax.axhline(test["recovered_fraction_mean"], color="k", lw=1, label=f"mean {test['recovered_fraction_mean']:.3f}")
    ax.set_xticks(idx, [str(np.round(s["x0"], 2).tolist()) for s in states], rotation=30, fontsize=7)
    ax.set_ylabel("recovered fraction")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title or "unseen test states")
    fig.tight_layout()
    return fig


def episodes(records: list[dict], title: str = ""):
    """Closed-loop cost over the training starts per episode (0 = nominal phase 1)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ep = [r["episode"] for r in records]
    ax.plot(ep, [r["cost"] for r in records], "o-", color="tab:orange")
    ax.set_xticks(ep)
    ax.set_xlabel("episode (0 = nominal MPC)")
    ax.set_ylabel("cost over the training starts")
    ax.grid(alpha=0.3)
    fig.suptitle(title or "learning over episodes")
    fig.tight_layout()
    return fig
