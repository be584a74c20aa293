"""TensorBoard logs laid out for comparison: one TensorBoard run per thing compared.

For a run directory ``<run>``:

- ``<run>/tb`` is the run's own TensorBoard run: its settings and final metrics as one
  row of the HParams dashboard (:meth:`RunLog.hparams`), the fit errors, the figures;
- ``<run>/tb/<name>`` holds one controller's closed loop (``nominal``, ``compensated``,
  ``oracle``, ``phase1``), all with the same tags (``closed_loop/stage_cost``,
  ``closed_loop/prediction_error``, ``closed_loop/<state name>``, ``closed_loop/<input name>``),
  so that TensorBoard overlays them in one chart per quantity, a colour per controller;
- episodes, the test set and tuning trials do the same (``<run>/tb/episodes/start<i>``,
  ``<run>/tb/test/<controller>``, ``<study>/tb/trial-<n>``).

``tensorboard --logdir runs`` then shows every run side by side; the HParams tab lists
one row per run (sortable by any setting or metric).
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as hparams_summary

#: Suffix of the event files the evaluation writes into a run's own TensorBoard run, so that an
#: evaluation run again (``--overwrite``) replaces them without touching what training wrote.
EVALUATE_SUFFIX = ".evaluate"


def tag(name: str) -> str:
    """A TensorBoard tag part from a display name: ``"position s"`` -> ``"position_s"``."""
    return re.sub(r"[^0-9A-Za-z_.\-]+", "_", name).strip("_") or "value"


def flat_hparams(d: dict, prefix: str = "") -> dict:
    """A nested settings dict as HParams values: ``{"esn.leak_rate": 0.4, ...}`` (``None`` as ``"none"``)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_hparams(v, key + "."))
        elif v is None:
            out[key] = "none"
        elif isinstance(v, (bool, int, float, str)):
            out[key] = v
        else:
            out[key] = str(v)
    return out


class RunLog:
    """The TensorBoard runs of one run directory (see the module docstring)."""

    def __init__(self, run_dir: Path, *, suffix: str = "") -> None:
        self.root = Path(run_dir) / "tb"
        self.suffix = suffix
        self._writers: dict[str, SummaryWriter] = {}
        self._steps: list[tuple[SummaryWriter, list]] = []                # closed-loop rows not written yet

    def writer(self, name: str | None = None) -> SummaryWriter:
        """The writer of the run's own TensorBoard run (``name=None``) or of ``<run>/tb/<name>``."""
        key = name or ""
        if key not in self._writers:
            self._writers[key] = SummaryWriter(log_dir=str(self.root / key), filename_suffix=self.suffix)
        return self._writers[key]

    def clear_evaluation(self, names) -> None:
        """Remove what an earlier evaluation wrote: its event files in the run's own TensorBoard
        run and the runs ``names`` (controllers, test set)."""
        for f in self.root.glob(f"events.out.tfevents.*{EVALUATE_SUFFIX}"):
            f.unlink()
        for name in names:
            shutil.rmtree(self.root / name, ignore_errors=True)

    def closed_loop(self, name: str, state_names, input_names, on_step=None, output_names=None):
        """A ``callback(k, record)`` for :func:`~mpc.run_closed_loop` that logs the step's stage cost,
        prediction error, states and inputs (trust weights and SQP iterations where given) to
        ``<run>/tb/<name>`` under ``closed_loop/...``; the trust weight of the residual's output
        ``i`` as ``closed_loop/trust_<output_names[i]>`` (default ``trust_<i>``). During the loop it only keeps the step's numbers:
        they are written by :meth:`flush` (or ``close``), so that forming TensorBoard's records,
        tens of microseconds each, and its writer's thread do not run between the loop's steps and
        slow the steps it times."""
        w = self.writer(name)
        s_tags = [f"closed_loop/{tag(n)}" for n in state_names]
        u_tags = [f"closed_loop/{tag(n)}" for n in input_names]
        t_tags = [f"closed_loop/trust_{tag(n)}" for n in output_names] if output_names is not None else None
        rows: list = []
        self._steps.append((w, rows))

        def log_step(k, rec):
            row = [("closed_loop/stage_cost", rec["stage_cost"]), ("closed_loop/prediction_error", rec["prediction_error"])]
            row += [(t, float(v)) for t, v in zip(s_tags, rec["x"])]
            row += [(t, float(v)) for t, v in zip(u_tags, rec["u"])]
            row += [(t_tags[i] if t_tags is not None else f"closed_loop/trust_{i}", float(v))
                    for i, v in enumerate(rec.get("trust", ()))]
            if "sqp_iterations" in rec:
                row.append(("closed_loop/sqp_iterations", rec["sqp_iterations"]))
            rows.append((k, row))
            if on_step is not None:
                on_step()
        return log_step

    def flush(self) -> None:
        """Write the closed-loop steps kept so far (:meth:`closed_loop`)."""
        for w, rows in self._steps:
            for k, row in rows:
                for t, v in row:
                    w.add_scalar(t, v, k)
            rows.clear()

    def hparams(self, settings: dict, metrics: dict) -> None:
        """One HParams row for this run: ``settings`` (flattened) and ``metrics`` (name -> number;
        ``None`` values are left out), written into the run's own TensorBoard run."""
        metrics = {k: float(v) for k, v in metrics.items() if v is not None}
        w = self.writer()
        exp, ssi, sei = hparams_summary(flat_hparams(settings), metrics)
        for summary in (exp, ssi, sei):
            w.file_writer.add_summary(summary)
        for k, v in metrics.items():
            w.add_scalar(k, v, 0)

    def close(self) -> None:
        self.flush()
        for w in self._writers.values():
            w.close()
        self._writers.clear()


def final_metrics(metrics: dict) -> dict:
    """The HParams metrics of an evaluation's ``metrics.json``: the three costs, the recovered
    fraction, the compensated step and update times, solver failures and fallbacks of each
    controller, the compensated run's trust weight (its mean over steps and outputs) and share of
    steps with the residual off, and the test set's mean and std when there is one."""
    out = {"metrics/recovered_fraction": metrics.get("recovered_fraction")}
    for name in ("nominal", "compensated", "oracle"):
        m = metrics.get(name, {})
        out[f"metrics/{name}_cost"] = m.get("cost")
        out[f"metrics/{name}_step_ms"] = m.get("step_ms_median")
        out[f"metrics/{name}_solver_failures"] = m.get("solver_failures")
        out[f"metrics/{name}_fallbacks"] = m.get("fallbacks")
    out["metrics/compensated_update_ms"] = metrics.get("compensated", {}).get("update_ms_median")
    out["metrics/compensated_prediction_rmse"] = metrics.get("compensated", {}).get("prediction_rmse")
    out["metrics/compensated_trust_off_fraction"] = metrics.get("compensated", {}).get("trust_off_fraction")
    trust = metrics.get("compensated", {}).get("trust_mean")
    out["metrics/compensated_trust_mean"] = sum(trust) / len(trust) if trust else None
    test = metrics.get("test")
    if test:
        out["metrics/test_recovered_fraction_mean"] = test.get("recovered_fraction_mean")
        out["metrics/test_recovered_fraction_std"] = test.get("recovered_fraction_std")
    return out
