"""The trainer on the "warp" physics backend (warp's CPU device): both stages train end to end, and
``env.backend`` / ``run.device`` reject bad values. The same code path runs on a GPU with
``run.device=cuda`` (``configs/gpu.yaml``)."""
import math

import pytest
import torch

from tests.training.conftest import tiny_config

TRAIN = ["env.backend=warp", "env.num_envs=16", "ppo.steps_per_env=16"]  # 256 frames per iteration, 2 iterations


def test_bad_backend_is_a_config_error():
    from torchrl_mmppo.training.config import ConfigError

    with pytest.raises(ConfigError, match=r"stage1.env.backend='bullet': must be one of \['mujoco', 'warp'\]"):
        tiny_config("env.backend=bullet")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_cuda_without_gpu_is_a_clear_error(tmp_path):
    from torchrl_mmppo.training import StageTrainer

    with pytest.raises(RuntimeError, match="run.device='cuda' but CUDA is not available"):
        StageTrainer(tiny_config("run.device=cuda"), 1, tmp_path / "stage1")


def test_warp_backend_trains_both_stages(tmp_path):
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    from torchrl_mmppo.training import StageTrainer
    from torchrl_mmppo.training.report import StageReport, _facts_table, read_metrics, stage_facts

    cfg = tiny_config(*TRAIN)
    rows = {}
    for stage in (1, 2):
        folder = tmp_path / f"stage{stage}"
        trainer = StageTrainer(cfg, stage, folder, init_from=tmp_path / "stage1" if stage == 2 else None)
        physics = trainer.base_env.physics
        assert physics.name == "warp" and physics.dtype == torch.float32
        assert trainer.collector.env_device == torch.device("cpu") == trainer.device  # run.device=cpu here
        before = [p.detach().clone() for p in trainer.actor.parameters()]
        try:
            trainer.train()
        finally:
            trainer.close()
        rows[stage] = read_metrics(folder / "metrics.csv")
        assert len(rows[stage]) == 2 and rows[stage][-1]["frames"] == 2 * 256
        assert any(not torch.equal(a, b.detach()) for a, b in zip(before, trainer.actor.parameters()))
        for key in ("train/reward", "loss/objective", "loss/critic"):
            assert all(math.isfinite(r[key]) for r in rows[stage]), key
        # the backend's overflow count reaches the metrics once per iteration, and the report's facts
        assert [r["physics/buffer_overflows"] for r in rows[stage]] == [0.0, 0.0]
        facts = stage_facts(rows[stage], iterations=2, frames=512, wall_time=1.0, min_lr=1e-5, max_lr=1e-2,
                            desired_kl=0.01, schedule="adaptive")
        assert facts["buffer_overflows"] == 0
        assert "| physics buffer overflows (warp; world-steps terminated) | 0 |" in "\n".join(
            _facts_table([StageReport("s", facts)]))
        if stage == 2:
            assert trainer.dagger is not None  # DAgger-MMPPO: the LoRA teacher rode along on the warp env
