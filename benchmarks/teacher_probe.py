"""Stage 2's two policies side by side: the student and the LoRA DAgger network of the same checkpoints.

Each stage-2 checkpoint given is evaluated twice under full physics (no root assist, deterministic, one
episode per clip from its first frame to its end, as ``learning.py`` evaluates): once with the student
acting, once with the DAgger network acting (its mean, ``("dagger", "loc")``). Whether the DAgger network
keeps up with the student says whether the teacher stays a useful target while balance is learned, or
goes stale at stage 1's level.

Run ``python benchmarks/teacher_probe.py RUN/stage2/checkpoints/ckpt_*.pt --json
benchmarks/results/teacher_probe.json`` (one thread; under a minute per checkpoint).
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, load_average, machine_info, report  # noqa: E402

KEYS = ("success_rate", "episode_s", "mpjpe_local_mm")


def dagger_policy(dagger):
    """The DAgger network as a policy: it writes ``action`` = its mean.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> net = TensorDictModule(lambda x: x + 1, in_keys=["x"], out_keys=[("dagger", "loc")])
        >>> dagger_policy(net)(TensorDict(x=torch.zeros(2), batch_size=[2]))["action"]
        tensor([1., 1.])
    """
    from torch import nn

    class DaggerPolicy(nn.Module):
        def __init__(self):
            super().__init__()
            self.dagger = dagger

        def forward(self, td):
            td = self.dagger(td)
            return td.set("action", td.get(("dagger", "loc")))

    return DaggerPolicy()


def evaluate_both(ckpt: Path) -> dict:
    """``{"iteration", "stage_frames", "student": metrics, "dagger": metrics}`` of one stage-2 checkpoint
    (``stage_frames``: the frames of stage 2 alone)."""
    import numpy as np

    from torchrl_mmppo.modules import make_dagger_network
    from torchrl_mmppo.rollout import evaluate_episodes
    from torchrl_mmppo.training.checkpoint import CheckpointManager
    from torchrl_mmppo.training.components import make_env, make_networks, split_clips
    from torchrl_mmppo.training.config import config_from_dict

    state = CheckpointManager.load(ckpt)
    if int(state["stage"]) != 2 or "dagger" not in state:
        raise SystemExit(f"{ckpt} is not a stage-2 checkpoint with a DAgger network")
    cfg = config_from_dict(state["config"])
    stage = copy.deepcopy(cfg.stage2)
    stage.env.nthread = 1
    ids = split_clips(stage.env)[0]
    stage.env.clips, stage.env.eval_clips = ids, None
    out = {"iteration": int(state["iteration"]), "stage_frames": int(state.get("frames", 0))}
    for who in ("student", "dagger"):
        env = make_env(stage, seed=12345, num_envs=len(ids), normalizer_state=state["normalizer"],
                       freeze_normalizer=True)
        env.base_env.root_assist_scale = 0.0
        actor, _ = make_networks(env, cfg.network)
        actor.load_state_dict(state["actor"])
        policy = actor.eval()
        if who == "dagger":
            t = stage.teacher
            dagger = make_dagger_network(actor, r=t.lora_r, alpha=t.lora_alpha, dropout=t.lora_dropout)
            dagger.load_state_dict(state["dagger"])
            policy = dagger_policy(dagger.eval())
        _, overall, _, _ = evaluate_episodes(env, policy, np.arange(len(ids)), ids, {c: "train" for c in ids},
                                             ref_steps=stage.env.ref_steps, max_steps=None)
        out[who] = {k: float(overall[k]) for k in KEYS}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+", help="stage-2 checkpoints")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    load_start = load_average()
    rows = {str(c): evaluate_both(c) for c in args.checkpoints}
    text = format_table(["checkpoint", "iteration", "student success", "student s", "student mm",
                         "DAgger success", "DAgger s", "DAgger mm"],
                        [[Path(c).name, r["iteration"], *[r["student"][k] for k in KEYS], *[r["dagger"][k] for k in KEYS]]
                         for c, r in rows.items()])
    return report({"checkpoints": rows, "machine": machine_info(load_start)}, args.json, text)


if __name__ == "__main__":
    main()
