"""The TensorBoard logs, read back with TensorBoard's own event reader: one run per controller with
the same tags, and one HParams row per run whose metrics are those of metrics.json."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.plugin_event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2
from tensorboard.util import tensor_util

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--steps", "15", "--horizon", "5", "--reservoir-size", "30", "--washout", "3", "--oracle-sqp-iters", "3",
        "--backend", "osqp"]


def run(script, *args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(ROOT / script), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def events(path: Path) -> EventAccumulator:
    """TensorBoard's own reader (the one its plugins use): scalars arrive as tensors."""
    acc = EventAccumulator(str(path), size_guidance={"tensors": 0})
    acc.Reload()
    return acc


def scalars(acc: EventAccumulator, tag: str) -> list[float]:
    return [float(tensor_util.make_ndarray(e.tensor_proto)) for e in acc.Tensors(tag)]


def scalar_tags(acc: EventAccumulator) -> set[str]:
    return {t for t in acc.Tags()["tensors"] if acc.SummaryMetadata(t).plugin_data.plugin_name == "scalars"}


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("tb")
    assert run("train.py", *ARGS, "--run-dir", "runs/a", cwd=cwd).returncode == 0
    res = run("evaluate.py", cwd=cwd)
    assert res.returncode == 0, res.stderr
    run_dir = cwd / "runs" / "a"
    return run_dir, json.loads((run_dir / "metrics.json").read_text())


@pytest.mark.slow
def test_each_controller_is_its_own_run_with_the_same_tags(logged):
    run_dir, metrics = logged
    tb = run_dir / "tb"
    expected = {"closed_loop/stage_cost", "closed_loop/prediction_error", "closed_loop/position_s",
                "closed_loop/velocity_v", "closed_loop/force_F", "closed_loop/sqp_iterations"}
    trust = {"closed_loop/trust_position_s", "closed_loop/trust_velocity_v"}   # the compensated model's, by output
    for name in ("nominal", "compensated", "oracle", "phase1"):
        acc = events(tb / name)
        assert scalar_tags(acc) == expected | (trust if name == "compensated" else set()), name
        costs = scalars(acc, "closed_loop/stage_cost")
        assert len(costs) == 15
        if name != "phase1":                                           # the logged costs sum to the run's cost
            assert sum(costs) == pytest.approx(metrics[name]["cost"], rel=1e-5)
    weights = scalars(events(tb / "compensated"), "closed_loop/trust_velocity_v")
    assert len(weights) == 15 and all(0.0 <= w <= 1.0 for w in weights)
    assert sum(weights) / len(weights) == pytest.approx(metrics["compensated"]["trust_mean"][1], rel=1e-6)
    # the run's own run holds no closed-loop tags: one chart overlays the controllers
    assert not any(t.startswith("closed_loop/") for t in scalar_tags(events(tb)))


@pytest.mark.slow
def test_one_hparams_row_per_run_with_the_final_metrics(logged):
    run_dir, metrics = logged
    acc = events(run_dir / "tb")
    tags = acc.Tags()
    assert "_hparams_/session_start_info" in tags["tensors"]
    info = plugin_data_pb2.HParamsPluginData.FromString(
        acc.SummaryMetadata("_hparams_/session_start_info").plugin_data.content).session_start_info
    assert info.hparams["esn.reservoir_size"].number_value == 30
    assert info.hparams["scenario"].string_value == "physical"
    final = {t: scalars(acc, t)[-1] for t in scalar_tags(acc) if t.startswith("metrics/")}
    assert final["metrics/recovered_fraction"] == pytest.approx(metrics["recovered_fraction"], rel=1e-6)
    for name in ("nominal", "compensated", "oracle"):
        assert final[f"metrics/{name}_cost"] == pytest.approx(metrics[name]["cost"], rel=1e-6)
        assert final[f"metrics/{name}_solver_failures"] == metrics[name]["solver_failures"]
    assert final["metrics/compensated_step_ms"] == pytest.approx(metrics["compensated"]["step_ms_median"], rel=1e-5)
    mean_trust = sum(metrics["compensated"]["trust_mean"]) / len(metrics["compensated"]["trust_mean"])
    assert final["metrics/compensated_trust_mean"] == pytest.approx(mean_trust, rel=1e-6)
    experiment = plugin_data_pb2.HParamsPluginData.FromString(
        acc.SummaryMetadata("_hparams_/experiment").plugin_data.content).experiment
    assert {m.name.tag for m in experiment.metric_infos} == set(final)


@pytest.mark.slow
def test_an_evaluation_run_again_replaces_its_logs(logged, tmp_path):
    run_dir, _ = logged
    cwd = run_dir.parent.parent
    before = sorted(p.name for p in (run_dir / "tb").iterdir())
    assert run("evaluate.py", "--overwrite", cwd=cwd).returncode == 0
    after = sorted(p.name for p in (run_dir / "tb").iterdir())
    assert len(after) == len(before)                                     # one evaluation's event file, not two
    assert len(scalars(events(run_dir / "tb" / "compensated"), "closed_loop/stage_cost")) == 15


def test_a_closed_loop_is_written_after_its_steps_not_between_them(tmp_path):
    """The callback only keeps the steps' numbers; ``flush`` writes them, every tag at its step."""
    import numpy as np

    from mpc.experiment.tblog import RunLog
    log = RunLog(tmp_path)
    cb = log.closed_loop("nominal", ("position s",), ("force F",))
    for k in range(3):
        cb(k, {"stage_cost": 1.0 + k, "prediction_error": 0.5, "x": np.array([0.1 * k]), "u": np.array([-k])})
    assert not (tmp_path / "tb" / "nominal").exists() or not events(tmp_path / "tb" / "nominal").Tags()["tensors"]
    log.flush()
    log.close()
    acc = events(tmp_path / "tb" / "nominal")
    assert scalars(acc, "closed_loop/stage_cost") == [1.0, 2.0, 3.0]
    assert scalars(acc, "closed_loop/force_F") == [0.0, -1.0, -2.0]
    assert [e.step for e in acc.Tensors("closed_loop/position_s")] == [0, 1, 2]
