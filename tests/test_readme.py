"""The README's commands and examples run as written."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.DOTALL)


def test_readme_starts_with_the_two_commands():
    cmds = re.findall(r"```bash\n(.*?)```", README, flags=re.DOTALL)
    assert "pip install" in cmds[0] and "train.py" in cmds[0] and "evaluate.py" in cmds[0]
    assert "pytest" in cmds[1]


def test_the_python_quickstart_runs_and_compensation_pays(capsys):
    quickstart = next(b for b in BLOCKS if "Phase 3" in b)
    ns: dict = {}
    exec(compile(quickstart, "README.md", "exec"), ns)
    assert ns["compensated"].cost < 0.9 * ns["phase1"].cost               # the learned residual helps
    assert ns["recovered"] > 0.8 and ns["oracle"].cost < ns["phase1"].cost   # and closes most of the gap
    assert "recovered fraction" in capsys.readouterr().out


def test_the_scripts_controller_from_python_gives_the_scripts_figures(capsys):
    block = next(b for b in BLOCKS if "fit_esn(" in b)
    ns: dict = {}
    exec(compile(block, "README.md", "exec"), ns)
    costs = ns["run"].costs
    assert costs["nominal"] == pytest.approx(1380.74, abs=0.01)          # the results table's physical row
    assert costs["oracle"] == pytest.approx(1173.44, abs=0.01)
    assert ns["run"].recovered_fraction > 0.95                          # its seeds' mean (min): 0.977 (0.976)
    assert "recovered fraction" in capsys.readouterr().out


def test_the_scenario_module_example_runs_through_the_scripts(tmp_path):
    module = next(b for b in BLOCKS if b.startswith("# my_module.py"))
    (tmp_path / "my_module.py").write_text(module)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)])}
    args = ["--scenario", "my_module:my_plant", "--steps", "30", "--horizon", "8", "--reservoir-size", "30",
            "--washout", "5", "--oracle-sqp-iters", "3", "--backend", "osqp", "--run-dir", "runs/mine"]
    for cmd in (["train.py", *args], ["evaluate.py"]):
        res = subprocess.run([sys.executable, str(ROOT / cmd[0]), *cmd[1:]], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
    assert (tmp_path / "runs" / "mine" / "metrics.json").is_file()
