"""End-to-end: the two scripts with tiny budgets, their errors, checkpoints, run directories, user scenarios."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import esn_torch
from mpc.experiment.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--steps", "25", "--horizon", "6", "--reservoir-size", "40", "--washout", "5", "--oracle-sqp-iters", "5"]


def run(script, *args, cwd, env=None):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(cwd)]), **(env or {})}
    return subprocess.run([sys.executable, str(ROOT / script), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("work")
    res = run("train.py", *TINY, "--run-dir", "runs/tiny", cwd=cwd)
    assert res.returncode == 0, res.stderr
    (cwd / "train.out").write_text(res.stdout)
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
    assert m["scenario"] == "physical" and m["diverged"] == []
    for name in ("nominal", "compensated", "oracle"):
        for key in ("cost", "final_state", "prediction_rmse", "step_ms_median", "status"):
            assert key in m[name]
        assert m[name]["status"] == "ok"
    assert m["compensated"]["update_ms_median"] is not None and m["nominal"]["update_ms_median"] is None
    gap = m["nominal"]["cost"] - m["oracle"]["cost"]
    expect = (m["nominal"]["cost"] - m["compensated"]["cost"]) / gap
    assert m["recovered_fraction"] == pytest.approx(expect)
    assert m["oracle"]["prediction_rmse"] < 1e-9
    train = json.loads((run_dir / "train.json").read_text())
    assert train["config"]["esn"]["ridge"] == train["ridge"]            # the chosen (or fixed) penalty is stored
    out = (cwd / "train.out").read_text()                               # the held-out error beside predicting nothing
    assert f"against {train['heldout_residual_rms']:.4f} for predicting no residual" in out
    assert (run_dir / "fig4_closed_loop.png").is_file()
    assert "recovered fraction" in res.stdout


def test_a_trained_run_loads_into_a_loop_of_ones_own_as_evaluate_runs_it(trained):
    """``mpc.experiment.load_run`` takes a run of train.py into Python: its controller, run from the
    scenario's x0 in a loop of one's own, costs what evaluate.py's compensated loop costs, and the
    run's network stays as fitted."""
    import mpc
    from mpc.experiment import latest_run, load_run
    cwd, run_dir = trained
    res = run("evaluate.py", "--run-dir", str(run_dir), "--overwrite", cwd=cwd)
    assert res.returncode == 0, res.stderr
    want = json.loads((run_dir / "metrics.json").read_text())["compensated"]["cost"]
    r = load_run(latest_run(cwd / "runs"))
    assert r.scenario.name == "physical" and r.config.esn.reservoir_size == 40
    pairs = json.loads((run_dir / "train.json").read_text())["config"]["control"]["input_gain_floor_pairs"]
    assert pairs in ("", "1:0") and r.config.control.input_gain_floor_pairs == pairs    # chosen by phase 2, kept
    assert r.controller().model.floored_pairs.tolist() == [[False], [pairs == "1:0"]]
    fitted = r.esn.w_out.clone()
    torch.manual_seed(r.config.seed)                                    # as evaluate.py seeds its loops
    traj = mpc.run_closed_loop(r.scenario.plant, r.controller(), r.scenario.x0, r.scenario.steps)
    assert traj.cost == pytest.approx(want, rel=1e-9) and traj.stats["rls_updates"] > 0
    assert torch.equal(r.esn.w_out, fitted)


@pytest.mark.slow
def test_train_refuses_to_overwrite_a_run(trained):
    cwd, _ = trained
    res = run("train.py", *TINY, "--run-dir", "runs/tiny", cwd=cwd)
    assert res.returncode == 2 and "exists and is not empty" in res.stderr and "Traceback" not in res.stderr


def test_a_run_directory_is_held_by_one_process_and_overwrite_leaves_no_earlier_result(tmp_path):
    """Another process holding the run directory refuses a second writer; a lock dies with its
    process; --overwrite removes the files an earlier run wrote (a user's own file stays); results
    are world-readable where the umask allows, as the figures are."""
    from mpc.experiment.runs import RunDirError, RunLock, new_run_dir, write_json
    d = tmp_path / "run"
    d.mkdir()
    code = f"from mpc.experiment.runs import RunLock; RunLock({str(d)!r}).acquire(); print('held', flush=True); " \
           "import time; time.sleep(60)"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirError, match=f"is in use by process {holder.pid}; wait for it"):
            new_run_dir(tmp_path, "x", str(d), overwrite=True)
    finally:
        holder.kill()
        holder.wait()
    for name in ("metrics.json", "test_set.png", "notes.txt"):
        (d / name).write_text("old")
    (d / "tb").mkdir()
    path, lock = new_run_dir(tmp_path, "x", str(d), overwrite=True)     # the killed holder's lock died with it
    assert sorted(p.name for p in path.iterdir()) == [".lock", "notes.txt"]
    with lock:
        with pytest.raises(RunDirError, match="in use by process"):
            _lock_in_child(path)
    RunLock(path).acquire().release()                                   # free again
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunDirError, match="is a file, not a directory"):
        new_run_dir(tmp_path, "x", str(f), overwrite=False)
    old = os.umask(0o022)
    try:
        write_json(tmp_path / "m.json", {"a": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "m.json").stat().st_mode & 0o777 == 0o644


def _lock_in_child(path):
    """Try the lock from another process: its refusal, raised here."""
    from mpc.experiment.runs import RunDirError
    code = f"from mpc.experiment.runs import RunLock; RunLock({str(path)!r}).acquire()"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    if res.returncode:
        raise RunDirError(res.stderr.strip().splitlines()[-1])


@pytest.mark.slow
def test_ctrl_c_ends_a_script_in_one_line(tmp_path):
    import signal
    import time
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), "--steps", "5000", "--run-dir", "runs/int"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))   # as from a terminal
    deadline = time.time() + 120
    while not (tmp_path / "runs" / "int" / ".lock").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2)                                                        # into phase 1 (of 5000 steps)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "train.py: interrupted", err
    assert "Traceback" not in err
    assert not (tmp_path / "runs" / "int" / "checkpoint.pt").exists()
    from mpc.experiment.runs import RunLock
    RunLock(tmp_path / "runs" / "int").acquire().release()             # let go on the way out


BAD = [
    (["--leak-rate", "-1"], "--leak-rate must be"),
    (["--reservoir-size", "-1"], "--reservoir-size must be"),
    (["--horizon", "-5"], "--horizon must be"),
    (["--ridge", "nan"], "--ridge must be a finite number"),
    (["--ridge", "abc"], "--ridge must be a number"),
    (["--reservoir-size", "abc"], "--reservoir-size must be an int, got 'abc'"),
    (["--degree", "400"], "--degree must be"),
    (["--shooting", "single", "--prepare-ahead"], "--prepare-ahead needs shooting 'multiple'"),
    (["--scenario", "nope"], "unknown scenario 'nope'"),
    (["--steps", "10", "--washout", "10"], "--train-fraction 0.7 of 10 steps leaves nothing after washout 10"),
    (["--qp-time-limit", "0"], "--qp-time-limit must be"),
    (["--measurement-noise", "0.1", "--scenario", "paper"], "state_range"),
    (["--measurement-noise", "2"], "--measurement-noise must be a finite number in [0, 1), got 2.0"),
    (["--jacobians-ahead", "--learn-after-input"], "--jacobians-ahead and learn_after_input exclude each other"),
    (["--config", "nowhere.json"], "cannot read --config"),
    (["--trust", "sometimes"], "--trust must be one of"),
    (["--trust-init", "1.5"], "--trust-init must be"),
    (["--trust-memory", "0.5"], "--trust-memory must be"),
    (["--trust-leverage", "-1"], "--trust-leverage must be"),
    (["--trust-prior", "0"], "--trust-prior must be a finite number > 0"),
    (["--trust-prior", "wide"], "--trust-prior must be a number"),
    (["--trust", "horizon", "--trust-leverage", "2"], "--trust-leverage weighs the 'one_step' trust"),
    (["--measurement-noise", "0.01", "--trust-leverage", "1"], "set --online-data measured with it"),
    (["--input-gain-floor", "-0.5"], "--input-gain-floor must be"),
    (["--excitation", "1.5"], "--excitation must be"),
    (["--input-ridge-factor", "0"], "--input-ridge-factor must be"),
    (["--input-ridge-select", "cv"], "--input-ridge-select must be one of"),
]


@pytest.mark.parametrize("args, message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_settings_fail_at_once_with_one_line(tmp_path, monkeypatch, capsys, args, message):
    sys.path.insert(0, str(ROOT))
    import train
    from mpc.experiment.cli import run_main

    monkeypatch.chdir(tmp_path)
    try:
        code = run_main("train.py", train.main, args)
    except SystemExit as exit:                                          # argparse's own errors
        code = exit.code
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert message in err and len(err.splitlines()) == 1 and err.startswith("train.py: error: ")
    assert not (tmp_path / "runs").exists()                            # before any work


def test_the_violation_line_names_the_state_that_left_the_bounds_farthest():
    sys.path.insert(0, str(ROOT))
    from evaluate import violation_line
    from mpc.experiment.scenarios import get_scenario
    sc = get_scenario("physical")
    metrics = {"nominal": {"state_bound_violation_max": 0.0, "state_bound_violation_steps": 0},
               "compensated": {"state_bound_violation_max": 2.5, "state_bound_violation_steps": 3,
                               "state_bound_violation_state": 1},
               "oracle": {}}
    assert violation_line(metrics, sc) == ("state bounds left by at most: nominal 0 (0 steps), compensated 2.5 in "
                                           f"{sc.state_names[1]} (3 steps)")
    from evaluate import BOUGHT, _bounds_note
    metrics["oracle"] = {"state_bound_violation_max": 0.0, "state_bound_violation_steps": 0}
    assert _bounds_note({**metrics, "recovered_fraction": 1.2}, sc) == f" ({BOUGHT})"   # above 1 by leaving them
    assert _bounds_note({**metrics, "recovered_fraction": 0.9}, sc) == ""
    metrics["oracle"]["state_bound_violation_max"] = 2.5                # as far out as the oracle: no note
    assert _bounds_note({**metrics, "recovered_fraction": 1.2}, sc) == ""


def test_the_gap_takes_measurement_noise_and_a_run_does_not(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT))
    import evaluate

    monkeypatch.chdir(tmp_path)
    assert evaluate.main(["--gap", "physical", "--measurement-noise", "0.01"]) == 0
    noisy = capsys.readouterr().out
    assert evaluate.main(["--gap", "physical"]) == 0
    clean = capsys.readouterr().out
    assert noisy.startswith("scenario physical: nominal cost") and noisy != clean      # the noise reached the loops
    assert evaluate.main(["--measurement-noise", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("evaluate.py: error: --measurement-noise goes with --gap: a trained run is evaluated with the "
                   "noise it was trained with")


def test_the_gap_of_the_test_states_a_line_each(monkeypatch, capsys):
    """``--gap NAME --test`` adds a line per test state (its costs, whether it has a yardstick, how far each
    loop left the bounds); a scenario without test states is refused in one line, before any loop runs."""
    sys.path.insert(0, str(ROOT))
    import evaluate
    from mpc.experiment.scenarios import get_scenario
    sc = get_scenario("two_mass")
    results = [{"state": 1, "x0": [0.5, -0.0], "nominal": 12.0, "oracle": 10.0, "nominal_violation": 0.25,
                "nominal_violation_state": 1, "oracle_violation": 0.0, "oracle_violation_state": None},
               {"state": 0, "x0": [1.0, 2.0], "nominal": 9.0, "oracle": 10.0}]
    lines = evaluate.gap_lines(results, sc)
    assert lines[0] == "  test state 0 [1.0, 2.0]: nominal 9.00, oracle 10.00; no yardstick (the oracle lost)"
    assert lines[1] == (f"  test state 1 [0.5, 0.0]: nominal 12.00, oracle 10.00, nominal / oracle = 1.2000; a "
                        f"yardstick; state bounds left by at most: nominal 0.25 in {sc.state_names[1]}, oracle 0")
    assert evaluate.main(["--gap", "paper", "--test"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "evaluate.py: error: --gap paper --test: the scenario has no test states (test_x0)"


def test_a_start_at_rest_on_the_reference_has_nothing_to_learn_and_no_gap(tmp_path, monkeypatch, capsys):
    """x0 on the reference: every cost is 0. train.py says there is nothing to learn (not that the targets
    are noisy), and the gap prints no ratio where it would divide by the oracle's cost of 0."""
    sys.path.insert(0, str(ROOT))
    import evaluate
    import train

    (tmp_path / "atref.py").write_text(textwrap.dedent("""
        from dataclasses import replace
        import numpy as np
        from mpc.experiment.scenarios import get_scenario
        def at_ref():
            return replace(get_scenario("physical"), name="at_ref", x0=np.zeros(2), steps=25)
    """))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    assert train.main(["--scenario", "atref:at_ref", *TINY[2:]]) == 0
    out = capsys.readouterr().out
    assert "there is nothing to learn" in out and "noisier than --ridge assumes" not in out
    assert evaluate.main(["--gap", "atref:at_ref"]) == 0
    assert "nominal / oracle = - (from x0 = [0.0, 0.0]" in capsys.readouterr().out


def test_bad_counts_of_the_test_set_are_refused_before_any_work(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT))
    import evaluate

    monkeypatch.chdir(tmp_path)                                         # no run to evaluate: refused first
    for args, line in ((["--test", "--test-seeds", "0", "-1"], "--test-seeds must be ints >= 0, got -1"),
                       (["--workers", "0"], "--workers must be an int >= 1, got 0"),
                       (["--threads", "-2"], "--threads must be an int >= 1, got -2"),
                       (["--steps", "0"], "--steps must be an int >= 1, got 0"),
                       (["--forgetting", "1.5"], "--forgetting must be in (0, 1], got 1.5"),
                       (["--test-seeds", "0", "1"], "--test-seeds goes with --test (the seeds of the unseen test "
                                                    "states' runs)"),
                       (["--gap", "physical", "--fail-if-worse"], "--fail-if-worse goes with a trained run, not "
                                                                  "--gap (which runs no compensated controller)")):
        assert evaluate.main(args) == 2
        assert capsys.readouterr().err.strip() == f"evaluate.py: error: {line}"
    with pytest.raises(SystemExit) as info:                             # a flag is spelt in full
        evaluate.main(["--worker", "1"])
    assert info.value.code == 2
    assert capsys.readouterr().err.strip() == ("evaluate.py: error: unrecognized arguments: --worker 1; "
                                               "did you mean --workers?")
    with pytest.raises(SystemExit):                                     # nothing near: no guess
        evaluate.main(["--frobnicate"])
    assert capsys.readouterr().err.strip() == "evaluate.py: error: unrecognized arguments: --frobnicate"
    with pytest.raises(SystemExit):                                     # a known flag after "--" is not misspelt
        evaluate.main(["--", "--workers", "3"])
    assert capsys.readouterr().err.strip() == "evaluate.py: error: unrecognized arguments: -- --workers 3"
    assert not (tmp_path / "runs").exists()


def test_tune_without_optuna_says_how_to_get_it(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT))
    import tune

    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, "optuna", None)                     # as if it were not installed
    assert tune.main(["--trials", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "esn-mpc[tune]" in err and err.startswith("tune.py: error: ")
    assert not (tmp_path / "runs").exists()


def test_tune_refuses_what_the_search_would_override_and_a_bad_storage_before_any_work(tmp_path, monkeypatch, capsys):
    pytest.importorskip("optuna")
    sys.path.insert(0, str(ROOT))
    import tune

    monkeypatch.chdir(tmp_path)
    for args, line in ((["--ridge-select", "cv"], "--ridge-select must be fixed in a search, which samples the ridge "
                                                  "and the reservoir itself; got cv"),
                       (["--storage", "nodir/study.db"], "the storage must be a database URL such as "
                                                         "sqlite:///runs/study.db, got 'nodir/study.db'"),
                       (["--reservoir-size", "100"], "--reservoir-size: tune.py searches it (its space: degree, "
                                                     "input_scaling, leak_rate, reservoir_size, ridge, "
                                                     "spectral_radius, start), so each trial would replace the value "
                                                     "given; drop it"),
                       (["--out-dir", "afile/t"], "cannot make the output folder afile/t: Not a directory")):
        (tmp_path / "afile").write_text("")
        assert tune.main(["--trials", "1", *args]) == 2
        assert capsys.readouterr().err.strip() == f"tune.py: error: {line}"
    assert not list(tmp_path.glob("runs/*/study.db"))                   # no study was started


def test_a_runs_root_that_cannot_be_made_and_a_config_file_of_the_wrong_kind_are_one_line(tmp_path):
    (tmp_path / "afile").write_text("")
    res = run("train.py", "--runs-root", "afile/runs", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip().startswith("train.py: error: cannot make the run directory "
                                                                 "afile/runs/"), res.stderr
    assert res.stderr.strip().endswith(": Not a directory")
    (tmp_path / "typo.json").write_text('{"config": {"reservoir_sise": 100}}')
    (tmp_path / "quoted.json").write_text('{"config": {"online": "false"}}')
    res = run("train.py", "--config", "typo.json", cwd=tmp_path)
    assert res.returncode == 2 and "unknown setting 'reservoir_sise' (did you mean 'reservoir_size'?)" in res.stderr
    res = run("train.py", "--config", "quoted.json", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip().endswith("must be true or false, got 'false' (in a JSON file: "
                                                               "true or false, without quotes)"), res.stderr
    assert not (tmp_path / "runs").exists()


def test_train_refuses_a_nonlinear_nominal_model_before_phase_1(tmp_path):
    """The compensated model plans with the nominal A and B: a nonlinear nominal model (which evaluate.py
    --gap can still run) is refused by train.py in one line, before any work."""
    (tmp_path / "nonlin.py").write_text(textwrap.dedent('''
        from dataclasses import replace
        from mpc.experiment.scenarios import physical
        def scenario():
            base = physical()
            return replace(base, name="nonlin", nominal=base.plant)
    '''))
    res = run("train.py", "--scenario", "nonlin:scenario", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip() == (
        "train.py: error: --scenario 'nonlin': the compensated model needs a linear nominal model "
        "(mpc.models.LinearModel; linearize_at makes one), got SpringDamper"), res.stderr
    assert not (tmp_path / "runs").exists()


def test_a_config_file_is_judged_with_the_flags_and_its_own_mistake_is_named_as_its():
    """Flags override the file: a file valid only with them is taken; a bad value in the file is the
    file's; a flag's is the flag's. A training flag given to evaluate.py says it is read from the run."""
    import tempfile

    from mpc.experiment.config import ExperimentConfig, OneLineParser, add_config_args, config_from_args, parse_config
    with tempfile.TemporaryDirectory() as d:
        both = Path(d) / "both.json"
        both.write_text('{"trust": "off", "trust_leverage": 0.5}')
        bad = Path(d) / "bad.json"
        bad.write_text('{"ridge": "abc"}')
        p = OneLineParser(prog="t")
        add_config_args(p)
        cfg = config_from_args(p.parse_args(["--config", str(both), "--trust", "one_step"]))
        assert cfg.control.trust == "one_step" and cfg.control.trust_leverage == 0.5
        with pytest.raises(esn_torch.ConfigError, match=rf"^--config {bad}: ridge must be a number, got str 'abc'"):
            config_from_args(p.parse_args(["--config", str(bad)]))
        assert config_from_args(p.parse_args(["--config", str(bad), "--ridge", "2"])).esn.ridge == 2.0
        with pytest.raises(SystemExit):
            parse_config(p, ["--config", str(both), "--ridge", "abc"])
        assert isinstance(cfg, ExperimentConfig)
    res = run("evaluate.py", "--scenario", "cstr", cwd=ROOT)
    assert res.returncode == 2 and res.stderr.strip().endswith(
        "--scenario is a training setting, which evaluate.py reads from the run (set it with train.py)")
    res = run("evaluate.py", "--test", "--test-seeds", "1", "1", cwd=ROOT)
    assert res.returncode == 2 and res.stderr.strip() == "evaluate.py: error: --test-seeds must differ, got 1 twice"
    res = run("evaluate.py", "--steps", "abc", cwd=ROOT)
    assert res.returncode == 2 and res.stderr.strip() == "evaluate.py: error: --steps must be an int, got 'abc'"


def test_a_bad_setting_on_the_real_command_line_prints_no_traceback(tmp_path):
    res = run("train.py", "--leak-rate", "-1", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip() == "train.py: error: --leak-rate must be a finite number in " \
        "(0, 1], got -1.0"


def test_help_documents_the_settings(tmp_path):
    res = run("train.py", "--help", cwd=tmp_path)
    for flag in ("--scenario", "--seed", "--run-dir", "--reservoir-size", "--spectral-radius", "--leak-rate",
                 "--degree", "--ridge", "--washout", "--horizon", "--start", "--config", "--threads"):
        assert flag in res.stdout
    res = run("evaluate.py", "--workers", "0", cwd=tmp_path)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    res = run("evaluate.py", "--gap", "physical", "--overwrite", cwd=tmp_path)     # would be ignored
    assert res.returncode == 2 and res.stderr.strip() == "evaluate.py: error: --overwrite goes with a trained run, " \
        "not --gap (which reads no run and writes nothing)"


def _payload(path, **kw):
    save_checkpoint(path, config={"a": 1}, esn_state={"w": torch.arange(5.0)}, data={"Z": torch.ones(3, 2)}, **kw)


def test_checkpoint_roundtrip_corruption_and_versions(tmp_path):
    path = tmp_path / "ck.pt"
    _payload(path)
    ck = load_checkpoint(path)
    assert ck["config"] == {"a": 1} and torch.equal(ck["esn_state"]["w"], torch.arange(5.0))
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint(tmp_path / "trunc.pt")
    flipped = bytearray(raw)
    flipped[-40] ^= 0x01                                                 # one bit of the body
    (tmp_path / "flip.pt").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(tmp_path / "flip.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="no header"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    _payload(tmp_path / "old.pt", format_version=1)
    with pytest.raises(CheckpointError, match="format 1, this library reads format 2"):
        load_checkpoint(tmp_path / "old.pt")
    _payload(tmp_path / "other.pt", library_version="0.1.0")
    with pytest.raises(CheckpointError, match=f"written by esn-mpc 0.1.0, this is {esn_torch.__version__}"):
        load_checkpoint(tmp_path / "other.pt")


def test_library_version_is_the_package_version():
    from importlib.metadata import version
    assert version("esn-mpc") == esn_torch.__version__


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
    ck["config"]["esn"]["reservoir_size"] = 41
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=ck["esn_state"], data=ck["data"])
    with pytest.raises(CheckpointError, match="does not match"):
        evaluate.load_run(other)
    res = run("evaluate.py", "--run-dir", str(other), cwd=cwd)
    assert res.returncode == 2 and "does not match" in res.stderr and len(res.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_evaluate_bad_run_dirs_fail_with_one_line_and_write_nothing(trained, tmp_path):
    """Through the real command line: a missing run directory, and a truncated checkpoint, exit 2
    with one line on stderr, before any work, and leave the run directory as it was."""
    cwd, run_dir = trained
    res = run("evaluate.py", "--run-dir", str(tmp_path / "nowhere"), cwd=cwd)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "nowhere").exists()
    broken = tmp_path / "broken"
    broken.mkdir()
    raw = (run_dir / "checkpoint.pt").read_bytes()
    (broken / "checkpoint.pt").write_bytes(raw[: len(raw) // 3])
    before = sorted(p.name for p in broken.iterdir())
    res = run("evaluate.py", "--run-dir", str(broken), cwd=cwd)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "corrupted or truncated" in res.stderr and "Traceback" not in res.stderr
    assert sorted(p.name for p in broken.iterdir()) == before


@pytest.mark.slow
def test_the_mlp_baseline_runs_through_both_scripts(tmp_path):
    """The scripts call every residual learner the same way: the MLP baseline trains and evaluates; a
    reservoir's setting beside it is refused in one line (it would be ignored)."""
    res = run("train.py", *TINY, "--residual", "mlp", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip() == "train.py: error: --reservoir-size: sets the ESN's " \
        "reservoir, which the 'mlp' residual has none of: drop it, or learn with --residual esn", res.stderr
    no_reservoir = [a for a in TINY if a not in ("--reservoir-size", "40")]
    res = run("train.py", *no_reservoir, "--residual", "mlp", "--mlp-width", "8", "--mlp-epochs", "50", "--run-dir",
              "runs/mlp", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    res = run("evaluate.py", "--run-dir", "runs/mlp", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "runs" / "mlp" / "metrics.json").read_text())
    assert m["compensated"]["status"] == "ok"


@pytest.mark.slow
def test_evaluate_accepts_a_reservoir_rescaled_with_other_rounding(trained, tmp_path):
    """``vals`` is rescaled by a computed spectral radius whose last bits depend on the LAPACK
    build and thread count: not another draw."""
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
    _, _, esn, _, _, _, _ = evaluate.load_run(other)
    assert torch.equal(esn.vals, state["vals"])                         # the stored network is the one used
    state["vals"] = state["vals"] * (1 + 1e-6)                          # not rounding any more
    save_checkpoint(other / "checkpoint.pt", config=ck["config"], esn_state=state, data=ck["data"])
    with pytest.raises(CheckpointError, match="'vals' differs"):
        evaluate.load_run(other)


def evaluated(cwd, run_dir) -> Path:
    """The run's metrics.json, evaluating it first where no earlier test did."""
    path = run_dir / "metrics.json"
    if not path.exists():
        assert run("evaluate.py", "--run-dir", str(run_dir), cwd=cwd).returncode == 0
    return path


@pytest.mark.slow
def test_evaluate_is_deterministic_and_does_not_overwrite(trained):
    cwd, run_dir = trained
    first = evaluated(cwd, run_dir)
    before = json.loads(first.read_text())
    res = run("evaluate.py", "--run-dir", str(run_dir), cwd=cwd)
    assert res.returncode == 2 and "--overwrite" in res.stderr
    res = run("evaluate.py", "--run-dir", str(run_dir), "--steps", "0", cwd=cwd)   # the bad value comes first
    assert res.returncode == 2 and "steps must be" in res.stderr and "--overwrite" not in res.stderr, res.stderr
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
    from mpc.experiment.pipeline import missing_yardstick
    lost = [st for st in t["states"] if missing_yardstick(st["nominal_cost"], st["oracle_cost"]) == "lost"]
    assert all(st["recovered_fraction_mean"] is None for st in lost)
    assert all(np.isfinite(st["recovered_fraction_mean"]) for st in t["states"] if st not in lost)
    assert all(np.isclose(st["compensated_over_nominal"], st["compensated_cost_mean"] / st["nominal_cost"])
               for st in t["states"])
    measured = [st for st in t["states"] if st["yardstick"]]              # 12 steps: some gaps within 1 %
    assert len(measured) == 8 - len(t["no_yardstick"])
    assert (t["recovered_fraction_mean"] is None) == (not measured)
    if t["no_yardstick"]:
        assert "starts without a yardstick (nominal within 1 % of the oracle" in res.stdout
    assert ("warning: on the test set" in res.stdout) == bool(t["worse_than_nominal"])
    assert (tmp_path / "runs" / "ts" / "test_set.png").is_file()


# A user's plant, in the user's own module: a tank with a square-root outflow (gravity drain)
# against its linearisation at an operating point; ``TANK_RUNAWAY=1`` turns the drain into a
# runaway reaction that no inflow can stop (a closed loop that diverges).
USER_MODULE = textwrap.dedent('''
    import os
    import numpy as np
    import torch
    from mpc import DynamicsModel, MPCSettings, linearize_at
    from mpc.experiment import Scenario, register_scenario

    class Tank(DynamicsModel):
        n_x, n_u = 1, 1
        def __init__(self, dt=0.5):
            self.dt, self.runaway = dt, bool(os.environ.get("TANK_RUNAWAY"))
        def rhs(self, x, u):
            if self.runaway:
                return 3.0 * x * x + 0.5 * u
            return -0.4 * torch.sqrt(torch.clamp(x, min=1e-6)) + 0.5 * u
        def stage(self, x, u, ctx=None):
            return x + self.dt * self.rhs(x, u)

    @register_scenario("user_tank")
    def user_tank() -> Scenario:
        plant = Tank()
        nominal = linearize_at(plant.rhs, [2.0], [0.4 * np.sqrt(2.0) / 0.5], dt=plant.dt)
        return Scenario(name="user_tank", description="a draining tank", plant=plant, nominal=nominal,
                        settings=MPCSettings(horizon=8, Q=np.eye(1), R=0.1 * np.eye(1), u_min=0.0, u_max=4.0,
                                             u_ref=[0.4 * np.sqrt(2.0) / 0.5], R_delta=0.05 * np.eye(1)),
                        x0=np.array([0.5]), reference=np.array([2.0]), steps=30, dt=plant.dt,
                        B_n=torch.eye(1, dtype=torch.float64), B_z=torch.eye(2, dtype=torch.float64),
                        train_x0=[np.array([3.0]), np.array([1.0])],
                        test_x0=[np.array(v) for v in ([0.8], [2.5], [3.5])],
                        state_names=("level h",), input_names=("inflow q",))
''')


@pytest.mark.slow
def test_a_users_scenario_module_runs_through_both_scripts_and_the_test_set(tmp_path):
    (tmp_path / "my_tank.py").write_text(USER_MODULE)
    args = ["--scenario", "my_tank:user_tank", "--reservoir-size", "30", "--washout", "3", "--train-states", "all",
            "--oracle-sqp-iters", "5", "--run-dir", "runs/tank"]
    res = run("train.py", *args, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    res = run("evaluate.py", "--test", "--test-seeds", "0", "--workers", "1", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "runs" / "tank" / "metrics.json").read_text())
    assert len(m["test"]["states"]) == 3 and m["test"]["diverged"] == 0
    assert all(m[n]["status"] == "ok" for n in ("nominal", "compensated", "oracle"))
    # the same checkpoint against the runaway plant: every loop diverges, said so, exit code 1
    res = run("evaluate.py", "--overwrite", cwd=tmp_path, env={"TANK_RUNAWAY": "1"})
    assert res.returncode == 1 and "diverged" in res.stderr and "Traceback" not in res.stderr
    changed = next(line for line in res.stderr.splitlines() if "has changed since this run was trained" in line)
    assert "the nominal model's A" in changed and "the plant's step from x0)" in changed   # its rhs changed
    m = json.loads((tmp_path / "runs" / "tank" / "metrics.json").read_text())
    assert m["diverged"] and m["recovered_fraction"] is None
    for name in m["diverged"]:
        assert m[name]["status"] == "diverged" and m[name]["cost"] is None and m[name]["diverged_at"] > 0


def test_a_run_the_learned_model_made_worse_says_so():
    import evaluate
    m = lambda comp, nom: {"compensated": {"cost": comp}, "nominal": {"cost": nom}}
    assert evaluate.worse_line(m(90.0, 100.0)) is None
    assert evaluate.worse_line(m(None, 100.0)) is None                   # diverged: its own error line
    line = evaluate.worse_line(m(123.456, 100.0))
    assert line.startswith("warning: the compensated controller cost 123.46, 23 % more than the nominal") and \
        "100.00" in line
    assert "0.001 % more than" in evaluate.worse_line(m(100.001, 100.0))      # the size, so a hair reads as one
    tie = 67071.37 * (1 + 3e-14)                                     # the same inputs, other rounding: no "worse"
    assert evaluate.worse_line(m(tie, 67071.37)) is None


def test_the_trust_line_counts_the_steps_a_check_replaced_a_hybrid():
    sys.path.insert(0, str(ROOT))
    import evaluate
    m = {"trust_mean": [0.9, 0.8], "trust_off_fraction": 0.0}
    assert evaluate.trust_line(m) == "trust weights: mean 0.90, 0.80, off on 0 % of the steps"
    line = evaluate.trust_line(m | {"trust_overrides": 7})
    assert line.endswith("; on 7 steps the weights would have weighed the outputs' residuals far apart, and the "
                         "plan used one weight for all outputs instead (it predicted better)")
    assert evaluate.trust_line({}) is None
    assert evaluate.trust_line(m | {"trust_off_fraction": 0.75}).startswith("compensation mostly off")


@pytest.mark.slow
def test_a_noisy_run_learns_from_smoothed_targets_with_the_windows_its_checkpoint_keeps(tmp_path):
    res = run("train.py", *TINY, "--measurement-noise", "0.02", "--run-dir", "runs/noisy", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / "runs" / "noisy"
    sys.path.insert(0, str(ROOT))
    import evaluate

    windows = evaluate.load_run(run_dir)[6]
    assert len(windows) == 2 and all(w == 0 or (w >= 5 and w % 2) for w in windows) and max(windows) > 0
    res = run("evaluate.py", "--run-dir", "runs/noisy", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["denoised"] is True and m["online_data"] == "smoothed" and m["compensated"]["status"] == "ok"
    assert m["compensated"]["update_ms_median"] is not None


def test_the_gain_report_warns_of_a_reversed_strong_coupling_and_notes_a_weak_one():
    sys.path.insert(0, str(ROOT))
    import train

    def pair(state, strength, same_sign):
        return {"state": state, "input": "u", "nominal": 1.0, "strength": strength, "median_ratio": 1.0,
                "same_sign": same_sign}

    weak = {"pairs": [pair("a", 1.0, 0.9), pair("b", 0.05, 0.1)], "flipped": ["b / u"]}
    lines = train.gain_report(weak, 0.5)
    assert len(lines) == 2 and "a / u 1.00x, same sign on 90 %" in lines[0] and "b / u" not in lines[0]
    assert lines[1].startswith("note: the learned model also reverses 1 weaker coupling (under 10% ")
    strong = {"pairs": [pair("a", 1.0, 0.2), pair("b", 0.05, 0.1)], "flipped": ["a / u", "b / u"]}
    lines = train.gain_report(strong, None)
    assert lines[1].startswith("warning: the learned model reverses the effect of the input on a / u along")
    assert "--input-gain-floor is off" in lines[1] and lines[2].startswith("note:")
    assert "nothing keeps the plan from believing it" in train.gain_report(strong, None, trust=False)[1]
    assert "try --excitation" in lines[1] and "(1 weaker coupling, " in lines[0] and "has it)" in lines[0]
    dithered = train.gain_report(strong, 0.5, excitation=0.1)[1]          # a dither already on: not "try" it
    assert "try --excitation" not in dithered and "with phase 1's dither of 0.1 too" in dithered
    assert "trust" not in train.gain_report(strong, 0.5, trust=False)[1].split(";")[-1]
    assert train.gain_report({"pairs": [pair("a", 1.0, 1.0)], "flipped": []}, 0.5)[1:] == []
    huge = pair("a", 1.0, 1.0) | {"median_ratio": 133215.64}                 # a readout fitted on 5 steps
    lines = train.gain_report({"pairs": [huge, pair("b", 0.05, 1.0) | {"median_ratio": 50.0}], "flipped": []}, 0.5)
    assert len(lines) == 2 and lines[1].startswith("warning: the learned model's input gain is more than 10 times the "
                                                   "nominal model's along the data on a / u 1.33e+05x: ")
    assert "b / u" not in lines[1]                                       # a weak coupling's ratio means little
    nothing = train.gain_report({"pairs": [], "flipped": []}, 0.5)      # the input acts through a delay only
    assert nothing == [nothing[0]] and "nothing to check" in nothing[0] and not nothing[0].endswith(": ")
    indexed = {"pairs": [pair("a", 1.0, 0.2) | {"index": [0, 0]}, pair("b", 1.0, 1.0) | {"index": [1, 0]}],
               "flipped": ["a / u"]}
    held = train.gain_report(indexed, 0.7, held="0:0")[-1]              # the pairs phase 2 chose
    assert held.startswith("the plan holds a / u at least 0.7 times the nominal gain") and "b / u" not in held
    assert "keeps only the nominal sign of each" in train.gain_report(indexed, 0.7, held="")[-1]
    for unchosen in ("all", "data", None):                              # nothing chosen: no such line
        assert len(train.gain_report(indexed, 0.7, held=unchosen)) == 2
    assert len(train.gain_report(indexed, None, held="0:0")) == 2       # no floor


def test_optional_settings_take_none_on_the_command_line():
    from mpc.experiment.config import parse_value

    for name in ("input_gain_floor", "guard_factor", "qp_time_limit", "episodes"):   # set by default or not
        assert parse_value(name, "none") is None and parse_value(name, " None") is None
    with pytest.raises(esn_torch.ConfigError, match=r"^guard_factor must be a number or none, got 'off'$"):
        parse_value("guard_factor", "off")
    with pytest.raises(esn_torch.ConfigError, match=r"^ridge must be a number, got 'none'$"):
        parse_value("ridge", "none")


@pytest.mark.parametrize("args, message", [
    (["--scenarios", "nope"], "unknown scenario 'nope'"),
    (["--scenarios", "paper", "--measurement-noise", "0.01"], "has no state_range"),
    (["--measurement-noise", "0.01", "--set", "trust_leverage=1"], "set --online-data measured with it"),
    (["--set", "ridge=-1"], "ridge must be"),
])
def test_never_worse_refuses_a_bad_setting_in_one_line_before_any_run(tmp_path, args, message):
    args = ["--scenarios", "physical", "--seeds", "0", *args] if "--scenarios" not in args else ["--seeds", "0", *args]
    res = run("benchmarks/never_worse.py", *args, cwd=tmp_path)
    err = res.stderr.strip()
    assert res.returncode == 1 and message in err, err
    assert len(err.splitlines()) == 1 and err.startswith("never_worse.py: error: ") and res.stdout == ""


@pytest.mark.slow
def test_evaluate_fails_if_worse_exactly_when_the_compensated_loop_cost_more(trained):
    cwd, run_dir = trained
    res = run("evaluate.py", "--run-dir", str(run_dir), "--overwrite", "--fail-if-worse", cwd=cwd)
    m = json.loads((run_dir / "metrics.json").read_text())
    worse = m["compensated"]["cost"] > m["nominal"]["cost"]
    assert res.returncode == (3 if worse else 0), res.stderr
    assert ("--fail-if-worse" in res.stderr) == worse


@pytest.mark.slow
def test_evaluate_fail_if_worse_returns_3_on_a_worse_run(trained, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT))
    import evaluate

    cwd, run_dir = trained
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(evaluate, "worse_line", lambda metrics: "warning: the compensated controller cost more")
    assert evaluate.main(["--run-dir", str(run_dir), "--overwrite", "--fail-if-worse"]) == 3
    assert capsys.readouterr().err.strip().endswith("on 1 loop(s) (--fail-if-worse)")


@pytest.mark.slow
def test_evaluate_says_when_it_replaces_test_set_results_without_them(trained):
    cwd, run_dir = trained
    metrics = evaluated(cwd, run_dir)
    m = json.loads(metrics.read_text())
    metrics.write_text(json.dumps({**m, "test": {"recovered_fraction_mean": 0.5}}))
    res = run("evaluate.py", "--run-dir", str(run_dir), "--overwrite", cwd=cwd)
    assert res.returncode == 0, res.stderr
    assert "held test-set results; this evaluation replaces it without them" in res.stdout
    assert "test" not in json.loads(metrics.read_text())


def test_a_runs_recovered_fraction_without_a_yardstick_says_so_with_the_cost_ratio():
    sys.path.insert(0, str(ROOT))
    import evaluate

    run = lambda nominal, compensated, oracle: {"nominal": {"cost": nominal}, "compensated": {"cost": compensated},
                                                "oracle": {"cost": oracle}, "recovered_fraction": -0.99}
    lost = evaluate._yardstick_note(run(467.89, 134.58, 804.61))        # the oracle lost the plant
    assert "no yardstick: the nominal controller costs less than the oracle" in lost and "0.288 times" in lost
    assert "is within 1 % of the oracle" in evaluate._yardstick_note(run(100.5, 102.0, 100.0))
    assert evaluate._yardstick_note(run(120.0, 110.0, 100.0)) == ""          # a gap of 20 %: nothing to add
    J = 67071.37                                                             # held at a bound: rounding's tie
    assert "no gap: the nominal controller and the oracle cost the same" in \
        evaluate._yardstick_note(run(J, J * (1 + 2e-14), J * (1 - 1e-14)) | {"recovered_fraction": None})


def test_a_monte_carlo_worker_warns_in_one_line_and_ends_quietly_on_ctrl_c():
    code = ("import os, signal, warnings; from mpc.experiment.montecarlo import _quiet_interrupt; _quiet_interrupt(); "
            "warnings.warn('a start left its bounds'); os.kill(os.getpid(), signal.SIGINT)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 130 and res.stderr == "worker: warning: a start left its bounds\n", res.stderr


def test_load_run_refuses_what_is_not_a_run_directory_in_one_line(tmp_path):
    from mpc.experiment import ExperimentConfig, RunDirError, load_run
    with pytest.raises(RunDirError, match="load_run takes a run directory's path, got NoneType"):
        load_run(None)
    (tmp_path / "metrics.json").write_text("{}")
    with pytest.raises(RunDirError, match=r"metrics.json is a file, not a run directory of train.py"):
        load_run(tmp_path / "metrics.json")
    with pytest.raises(RunDirError, match="is not there"):
        load_run(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_run(tmp_path)
    cfg = ExperimentConfig().replace(ridge=30.0, sqp_iters=2)            # a group's setting by its flat name
    assert (cfg.ridge, cfg.sqp_iters) == (cfg.esn.ridge, cfg.control.sqp_iters) == (30.0, 2)
    with pytest.raises(AttributeError, match="no attribute 'ridgee'"):
        cfg.ridgee
