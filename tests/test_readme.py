"""The README's extension example runs as written."""
import re
from pathlib import Path

import numpy as np

from mpc import scenarios
from mpc.pipeline import collect

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_new_plant_and_scenario_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.DOTALL)
    assert len(blocks) >= 2
    ns: dict = {}
    assert "my_pendulum" not in scenarios.scenario_names()
    try:
        for block in blocks:
            exec(compile(block, "README.md", "exec"), ns)
        sc = scenarios.get_scenario("my_pendulum", steps=15)
        traj = collect(sc)
        assert np.all(np.isfinite(traj.x)) and abs(traj.x[-1, 0]) < abs(traj.x[0, 0])
    finally:
        scenarios._REGISTRY.pop("my_pendulum", None)


def test_readme_starts_with_the_two_commands():
    cmds = re.findall(r"```bash\n(.*?)```", README, flags=re.DOTALL)
    assert "pip install" in cmds[0] and "train.py" in cmds[0] and "evaluate.py" in cmds[0]
    assert "pytest" in cmds[1]
