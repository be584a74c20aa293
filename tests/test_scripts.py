"""End-to-end: the two scripts with tiny budgets, checkpoints, run directories."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpc.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--steps", "25", "--horizon", "6", "--reservoir-size", "40", "--washout", "5", "--oracle-sqp-iters", "5"]


def run(script, *args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(ROOT / script), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("work")
    res = run("train.py", *TINY, "--run-dir", "runs/tiny", cwd=cwd)
    assert res.returncode == 0, res.stderr
    return cwd, cwd / "runs" / "tiny"


@pytest.mark.slow
def test_train_then_evaluate_latest(trained):
    cwd, run_dir = trained
    for name in ("checkpoint.pt", "fig5_residual.png", "train.json"):
        assert (run_dir / name).is_file()
    assert (cwd / "runs" / "LATEST").read_text().strip() == str(run_dir.resolve())
    res = run("evaluate.py", cwd=cwd)                                   # no arguments: the latest run
    assert res.returncode == 0, res.stderr
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["scenario"] == "physical"
    for name in ("nominal", "compensated", "oracle"):
        for key in ("cost", "final_state", "prediction_rmse", "step_ms_median"):
            assert key in m[name]
    assert m["compensated"]["update_ms_median"] is not None
    gap = m["nominal"]["cost"] - m["oracle"]["cost"]
    expect = (m["nominal"]["cost"] - m["compensated"]["cost"]) / gap
    assert m["recovered_fraction"] == pytest.approx(expect)
    assert m["oracle"]["prediction_rmse"] < 1e-9
    train = json.loads((run_dir / "train.json").read_text())
    assert train["config"]["ridge"] == train["ridge"]                  # the chosen (or fixed) penalty is stored
    assert (run_dir / "fig4_closed_loop.png").is_file()
    assert any((run_dir / "tb").iterdir())
    assert "recovered fraction" in res.stdout


@pytest.mark.slow
def test_train_refuses_to_overwrite_a_run(trained):
    cwd, _ = trained
    res = run("train.py", *TINY, "--run-dir", "runs/tiny", cwd=cwd)
    assert res.returncode != 0 and "exists and is not empty" in res.stderr


def test_help_documents_the_settings(tmp_path):
    res = run("train.py", "--help", cwd=tmp_path)
    for flag in ("--scenario", "--seed", "--run-dir", "--reservoir-size", "--spectral-radius", "--leak-rate",
                 "--degree", "--ridge", "--washout", "--horizon"):
        assert flag in res.stdout
    bad = run("train.py", "--scenario", "nope", cwd=tmp_path)
    assert bad.returncode != 0 and "physical" in bad.stderr
    bad = run("train.py", "--prepare-ahead", cwd=tmp_path)              # before any training work
    assert bad.returncode != 0 and "--shooting multiple" in bad.stderr and not (tmp_path / "runs").exists()


def _payload(path):
    save_checkpoint(path, config={"a": 1}, esn_state={"w": torch.arange(5.0)}, data={"Z": torch.ones(3, 2)})


def test_checkpoint_roundtrip_and_corruption(tmp_path):
    path = tmp_path / "ck.pt"
    _payload(path)
    ck = load_checkpoint(path)
    assert ck["config"] == {"a": 1} and torch.equal(ck["esn_state"]["w"], torch.arange(5.0))
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "trunc.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_content_tampering_is_detected(tmp_path):
    path = tmp_path / "ck.pt"
    _payload(path)
    ck = torch.load(path, weights_only=True)
    ck["esn_state"]["w"][0] = 42.0                                       # valid file, wrong content
    torch.save(ck, path)
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path)


@pytest.mark.slow
def test_evaluate_rejects_a_checkpoint_from_another_config(trained, tmp_path):
    cwd, run_dir = trained
    sys.path.insert(0, str(ROOT))
    import evaluate

    ck = load_checkpoint(run_dir / "checkpoint.pt")
    other = tmp_path / "other"
    other.mkdir()
    ck["config"]["seed"] = 7                                             # reservoir drawn from another seed
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=ck["esn_state"], data=ck["data"])
    with pytest.raises(CheckpointError, match="differs"):
        evaluate.load_run(other)
    ck["config"]["reservoir_size"] = 41
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=ck["esn_state"], data=ck["data"])
    with pytest.raises(CheckpointError, match="does not match"):
        evaluate.load_run(other)
    res = run("evaluate.py", "--run-dir", str(other), cwd=cwd)
    assert res.returncode != 0 and "does not match" in res.stderr


@pytest.mark.slow
def test_evaluate_accepts_a_reservoir_rescaled_with_other_rounding(trained, tmp_path):
    """``vals`` is rescaled by a computed spectral radius whose last bits depend on the LAPACK
    build and thread count (OPENBLAS_NUM_THREADS=1 changed them here): not another draw."""
    sys.path.insert(0, str(ROOT))
    import evaluate

    _, run_dir = trained
    ck = load_checkpoint(run_dir / "checkpoint.pt")
    other = tmp_path / "rounded"
    other.mkdir()
    state = dict(ck["esn_state"])
    state["vals"] = state["vals"] * (1 + 4e-16)                         # a few ulps
    assert not torch.equal(state["vals"], ck["esn_state"]["vals"])
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=state, data=ck["data"])
    _, _, esn, _, _ = evaluate.load_run(other)
    assert torch.equal(esn.vals, state["vals"])                         # the stored network is the one used
    state["vals"] = state["vals"] * (1 + 1e-6)                          # not rounding any more
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=state, data=ck["data"])
    with pytest.raises(CheckpointError, match="'vals' differs"):
        evaluate.load_run(other)


@pytest.mark.slow
def test_evaluate_is_deterministic_and_does_not_overwrite(trained):
    cwd, run_dir = trained
    first = run_dir / "metrics.json"
    if not first.exists():
        assert run("evaluate.py", "--run-dir", str(run_dir), cwd=cwd).returncode == 0
    before = json.loads(first.read_text())
    res = run("evaluate.py", "--run-dir", str(run_dir), cwd=cwd)
    assert res.returncode != 0 and "--overwrite" in res.stderr
    assert run("evaluate.py", "--run-dir", str(run_dir), "--overwrite", cwd=cwd).returncode == 0
    after = json.loads(first.read_text())

    def strip(m):   # wall-clock timings are the only measurements that may differ
        return {k: strip(v) if isinstance(v, dict) else v for k, v in m.items() if not k.endswith("_ms_median")}

    assert strip(before) == strip(after)


@pytest.mark.slow
def test_evaluate_test_set_mode(tmp_path):
    args = ["--steps", "12", "--horizon", "4", "--reservoir-size", "20", "--washout", "3", "--oracle-sqp-iters", "3",
            "--train-states", "all", "--backend", "osqp", "--episodes", "1", "--prepare-ahead", "--shooting", "multiple",
            "--jacobians", "analytic", "--run-dir", "runs/ts"]
    assert run("train.py", *args, cwd=tmp_path).returncode == 0
    train = json.loads((tmp_path / "runs" / "ts" / "train.json").read_text())
    assert [r["episode"] for r in train["episodes"]] == [0, 1]
    assert (tmp_path / "runs" / "ts" / "episodes.png").is_file()
    res = run("evaluate.py", "--test", "--test-seeds", "0", "1", "--workers", "2", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "runs" / "ts" / "metrics.json").read_text())
    t = m["test"]
    assert len(t["states"]) == 8 and t["seeds"] == 2
    for name in ("nominal", "compensated", "oracle"):                  # steps after the first were prepared
        assert m[name]["prepared_steps"] == 11 and m[name]["prepare_ms_median"] > 0
    for key in ("recovered_fraction_mean", "recovered_fraction_std"):
        assert np.isfinite(t[key])
    assert (tmp_path / "runs" / "ts" / "test_set.png").is_file()
