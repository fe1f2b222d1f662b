"""Every tutorial runs end to end with a tiny budget (each as its own process, like a user would)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "01_compose_losses.py": ["--frames", "256", "--num-envs", "4", "--steps-per-env", "16", "--epochs", "1"],
    "02_stage1.py": ["--iterations", "2", "--num-envs", "4", "--steps-per-env", "8", "--out", "{tmp}"],
    "03_stage2_lora_dagger.py": ["--iterations", "2", "--num-envs", "4", "--steps-per-env", "8",
                                 "--init-from", "{tmp}", "--out", "{tmp}"],
    "04_amp_style_reward.py": ["--iterations", "2", "--num-envs", "4", "--steps-per-env", "8", "--disc-steps", "2"],
    "05_rnd_and_symmetry.py": ["--num-envs", "4", "--rnd-steps", "5", "--mirror-steps", "5",
                               "--trainer-iterations", "1", "--out", "{tmp}"],
}
EXPECT = {
    "01_compose_losses.py": "loss_dagger",
    "02_stage1.py": "eval of",
    "03_stage2_lora_dagger.py": "frozen base weights unchanged: True",
    "04_amp_style_reward.py": "style reward",
    "05_rnd_and_symmetry.py": "target network unchanged: True",
}


def test_every_tutorial_is_tested():
    assert sorted(p.name for p in (ROOT / "tutorials").glob("[0-9][0-9]_*.py")) == sorted(TINY)


@pytest.mark.parametrize("name", sorted(TINY))
def test_tutorial_runs(name, tmp_path):
    # 03 trains its own tiny stage 1 when {tmp} has none, so every tutorial runs on its own
    args = [a.replace("{tmp}", str(tmp_path)) for a in TINY[name]]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, str(ROOT / "tutorials" / name), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert EXPECT[name] in proc.stdout, proc.stdout[-2000:]
