"""Every tutorial runs end to end with a tiny budget (each as its own process, like a user would)."""
import math
import os
import re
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
    "06_export_and_play.py": ["--iterations", "2", "--num-envs", "4", "--steps-per-env", "8", "--steps", "10",
                              "--out", "{tmp}"],
}
NUMBER = r"(-?\d+\.\d+(?:e[-+]\d+)?|nan)"


def _floats(pattern: str, text: str) -> list[tuple[float, ...]]:
    found = re.findall(pattern.replace("{n}", NUMBER), text)
    assert found, f"no match for {pattern!r} in:\n{text[-2000:]}"
    return [tuple(float(x) for x in (m if isinstance(m, tuple) else (m,))) for m in found]


def check_01(out: str) -> None:
    """Every iteration's DAgger loss is finite and >= 0 (it is updated every iteration); the imitation term is finite."""
    for imitation, dagger in _floats(r"imitation {n} .*loss_dagger {n}", out):
        assert math.isfinite(imitation) and math.isfinite(dagger) and dagger >= 0
    (first, last), = _floats(r"first -> last iteration: {n} -> {n}", out)
    assert 0 < first <= 1 and 0 < last <= 1


def check_02(out: str) -> None:
    """With the root held on the reference, the zero-residual control tracks both clips to their end."""
    (success, seconds, possible), = _floats(r"eval zero-residual control: success {n}, {n} s of {n} s", out)
    assert success == 1.0 and seconds == possible
    (success, seconds, possible), = _floats(r"eval policy: success {n}, {n} s of {n} s", out)
    assert 0 <= success <= 1 and 0 < seconds <= possible


def check_03(out: str) -> None:
    (moved,), = _floats(r"LoRA parameters moved by {n} in total", out)
    assert moved > 0 and "frozen base weights unchanged: True" in out
    rhos = [r for (r,) in _floats(r"rho {n}", out)]
    assert rhos == sorted(rhos, reverse=True) and rhos[0] <= 0.9


def check_04(out: str) -> None:
    """The mixed reward is (1 - w) task + w style with w = 0.5, and the style reward lies in [0, 1]."""
    for style, task, mixed in _floats(r"style reward {n}  reward task {n} -> mixed {n}", out):
        assert 0 <= style <= 1
        assert mixed == pytest.approx(0.5 * task + 0.5 * style, abs=2e-3)  # printed with 3 decimals


def check_05(out: str) -> None:
    """RND's bonus falls where the predictor trained and stays higher on a fresh batch; the mirror loss falls."""
    (first, seen, novel), = _floats(r"RND intrinsic reward: {n} at first, {n} after .* batch, {n} on a fresh", out)
    assert seen < first and novel > seen and "target network unchanged: True" in out
    (start, end), = _floats(r"mirror loss of an untrained actor {n} -> {n}", out)
    assert end < start


def check_06(out: str) -> None:
    """The export equals the training network on real observations and play reports what eval reports."""
    (samples, diff), = _floats(r"training network on (\d+) env observations: {n}", out)
    assert samples >= 100 and diff <= 1e-5
    (formula,), = _floats(r"formula vs the env's: {n}", out)
    assert formula <= 1e-6  # float32 rounding of the same formula
    assert "play == eval: True" in out


CHECKS = {"01_compose_losses.py": check_01, "02_stage1.py": check_02, "03_stage2_lora_dagger.py": check_03,
          "04_amp_style_reward.py": check_04, "05_rnd_and_symmetry.py": check_05, "06_export_and_play.py": check_06}


def test_every_tutorial_is_tested():
    assert sorted(p.name for p in (ROOT / "tutorials").glob("[0-9][0-9]_*.py")) == sorted(TINY)


@pytest.mark.parametrize("name", sorted(TINY))
def test_tutorial_runs(name, tmp_path):
    # 03 trains its own tiny stage 1 when {tmp} has none, so every tutorial runs on its own
    args = [a.replace("{tmp}", str(tmp_path)) for a in TINY[name]]
    # PYTHONPATH: the tutorial imports this checkout's package, not whichever one is installed
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, str(ROOT / "tutorials" / name), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    CHECKS[name](proc.stdout)
    assert "What the numbers mean:" in proc.stdout
