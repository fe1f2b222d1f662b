"""The GPU benchmark options, checked on the CPU: ``--device`` of bench_update, ``--config`` of bench_train,
and the GPU check script's syntax. The GPU numbers themselves come from ``benchmarks/gpu_check.sh``."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


def _run(script: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_bench_update_device_cpu_records_the_device(tmp_path):
    out = tmp_path / "update.json"
    _run("bench_update.py", "--quick", "--device", "cpu", "--variants", "clip_ppo", "mmppo_full",
         "--no-breakdown", "--json", str(out))
    result = json.loads(out.read_text())
    assert result["config"]["device"] == "cpu"
    assert set(result["seconds_per_1k_frames"]) == {"clip_ppo", "mmppo_full"}
    assert all(v > 0 for v in result["seconds_per_1k_frames"].values())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_bench_update_cuda_without_gpu_is_a_clear_error():
    proc = _run("bench_update.py", "--quick", "--device", "cuda", check=False)
    assert proc.returncode == 2
    assert "--device cuda" in proc.stderr and "no CUDA GPU" in proc.stderr


def test_bench_train_reads_a_config_file(tmp_path):
    config = tmp_path / "tiny.yaml"
    config.write_text("env:\n  num_envs: 4\nppo:\n  steps_per_env: 8\n  num_minibatches: 2\n")
    out = tmp_path / "train.json"
    _run("bench_train.py", "--preset", "smoke", "--iterations", "1", "--skip", "0", "--config", str(config),
         "--json", str(out))
    result = json.loads(out.read_text())
    assert result["config"]["config_file"] == str(config)
    assert result["config"]["num_envs"] == 4 and result["config"]["device"] == "cpu"
    assert result["stages"]["stage1"]["frames_per_iteration"] == 32


def test_gpu_check_script_parses():
    proc = subprocess.run(["bash", "-n", str(ROOT / "benchmarks" / "gpu_check.sh")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh")], capture_output=True, text=True)
    assert proc.returncode != 0 and "usage" in proc.stderr


def test_bench_env_warp_backend_on_cpu(tmp_path):
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    out = tmp_path / "env.json"
    _run("bench_env.py", "--backend", "warp", "--device", "cpu", "--num-envs", "2", "--steps", "2", "--rounds", "1",
         "--json", str(out))
    result = json.loads(out.read_text())
    assert result["backend"] == "warp" and result["device"] == "cpu"
    size = result["sizes"]["2"]
    assert size["env_steps_per_s"] > 0 and size["physics_steps_per_s"] > 0 and 0 <= size["task_fraction"] < 1
    assert size["overflow_report"] is None and "warp" in result["machine"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_bench_env_cuda_without_gpu_is_a_clear_error():
    proc = _run("bench_env.py", "--backend", "warp", "--device", "cuda", "--num-envs", "2", check=False)
    assert proc.returncode == 2 and "no CUDA GPU" in proc.stderr


def test_bench_train_profiles_times_each_profile_and_its_ratio(tmp_path):
    """--profiles: one timed run per profile under that profile (recorded per round), the ratios to the
    first profile computed from the medians; an unknown profile is refused with the known ones."""
    out = tmp_path / "profiles.json"
    _run("bench_train.py", "--quick", "--profiles", "dm_control", "fast_noself", "--json", str(out))
    result = json.loads(out.read_text())
    assert result["config"]["profiles"] == ["dm_control", "fast_noself"]
    fps = result["frames_per_s"]
    for stage in ("stage1", "stage2"):
        assert result["ratio_to_first"]["dm_control"][stage] == 1.0
        assert result["ratio_to_first"]["fast_noself"][stage] == fps["fast_noself"][stage] / fps["dm_control"][stage]
        assert fps["fast_noself"][stage] == result["rounds"]["fast_noself"][0]["stages"][stage]["frames_per_s"]
    assert [r["physics_profile"] for p in ("dm_control", "fast_noself") for r in result["rounds"][p]] == \
        ["dm_control", "fast_noself"]
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_train.py"), "--quick", "--profiles", "fastest"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "unknown physics profiles ['fastest']" in proc.stderr and "fast_noself" in proc.stderr
