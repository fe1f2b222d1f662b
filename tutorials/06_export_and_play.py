"""06 - Deploy: export a trained policy, drive the humanoid with it like a robot program, play it back.

`export_policy` turns a run's final stage-2 student into ONE module (TorchScript or ONNX) that takes
RAW observations and returns the actuator command: the observation normaliser, the Gaussian mean and
the reference-residual action transform are folded in. Next to it, `policy.json` says exactly what
goes in: the flat `observation` and `ref_observation` vectors (every term's key, offset and size),
the `ref_mask`, and the `reference_action` with the formula that computes it.

Below, a hand-written control loop uses only `torch.jit.load` (or onnxruntime), numpy and that JSON,
the way code on a robot computer would; the env stands in for the robot. Then `play` runs the same
export through the eval protocol, and its metrics equal `eval` of the training run.

Run:  python tutorials/06_export_and_play.py                   (trains a ~1 min smoke run first)
      python tutorials/06_export_and_play.py --run runs/X --format onnx
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from torchrl_mmppo.deploy import export_policy, play
from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.training import evaluate_checkpoint, train_run
from torchrl_mmppo.deploy.export import find_checkpoint
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    run: str = ""
    """a trained run folder; empty: train a smoke run into <out>/run first"""
    out: str = "runs/tutorial_export"
    format: str = "torchscript"
    """torchscript or onnx (needs pip install '.[onnx]')"""
    iterations: int = 3
    """iterations per stage of the smoke run"""
    num_envs: int = 8
    steps_per_env: int = 16
    steps: int = 30
    """control steps of the hand-written loop and of the eval / play episodes"""


def load_module(export_dir: Path, meta: dict):
    """The exported module as a function of numpy arrays: the only piece a robot program needs."""
    if meta["format"] == "torchscript":
        module = torch.jit.load(str(export_dir / meta["file"]))
        return lambda *xs: module(*map(torch.from_numpy, xs)).numpy()
    import onnxruntime

    session = onnxruntime.InferenceSession(str(export_dir / meta["file"]), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    return lambda *xs: session.run(None, dict(zip(names, xs)))[0]


def flat(td, spec: dict) -> np.ndarray:
    """One input vector per sample: the terms of `spec` in policy.json order, each flattened row-major."""
    n = td.batch_size[0]
    return np.concatenate([td[tuple(t["key"])].numpy().reshape(n, t["size"]) for t in spec["terms"]], axis=-1)


def main(args: Args) -> None:
    torch.set_num_threads(1)
    out = Path(args.out)
    run = Path(args.run) if args.run else out / "run"
    if not args.run:
        train_run(preset="smoke", out=run, overrides=[
            f"iterations={args.iterations}", f"env.num_envs={args.num_envs}", f"ppo.steps_per_env={args.steps_per_env}",
            "run.progress=false", "run.render=false", "run.eval_episodes=0", "run.num_threads=1"])

    # 1. export: one module + policy.json
    meta_path = export_policy(run, out / "export", format=args.format)
    meta = json.loads(meta_path.read_text())
    print(f"exported {meta['network']} of stage {meta['source']['stage']} ({meta['backbone']}) to {meta_path.parent}")
    for spec in meta["inputs"]:
        terms = ", ".join(f"{t['key'][1]}[{t['size']}]" for t in spec.get("terms", []))
        print(f"  input {spec['name']:17s} {spec['dtype']:7s} {spec['shape']}  {terms}")
    print(f"  largest difference to the training network on {meta['parity']['samples']} env observations: "
          f"{meta['parity']['max_abs_diff']:.1e}")

    # 2. a robot-style control loop: numpy arrays in the documented layout, nothing from the training code
    policy = load_module(meta_path.parent, meta)
    doc = meta["reference_action"]
    low, high, to_mocap = np.array(doc["low"]), np.array(doc["high"]), doc["actuator_to_mocap"]
    # the loop ignores rewards; this run trained on the bundled clips (env.motions null: no motion file to read)
    settings = {k: v for k, v in meta["env"].items() if k not in ("reward_weights", "motions")}
    env = HumanoidMimicEnv(num_envs=2, seed=0, **settings)
    td = env.reset(clip_index=[0, 1], frame_index=0, ref_mask=True)
    worst_formula_error, steps = 0.0, 0
    for steps in range(1, args.steps + 1):
        obs, ref = flat(td, meta["inputs"][0]), flat(td, meta["inputs"][1])
        q_next = td["ref_observation", "joints"].numpy()[:, :56]  # the first of the K reference frames: t + 1
        ref_action = np.clip((2 * q_next[:, to_mocap] - (high + low)) / (high - low), -1, 1).astype(np.float32)
        env_ref_action = np.asarray(env.core.reference_action(1), dtype=np.float32)
        worst_formula_error = max(worst_formula_error, float(np.abs(ref_action - env_ref_action).max()))
        action = policy(obs, ref, td["ref_mask"].numpy(), ref_action)
        td = env.step(td.set("action", torch.from_numpy(action)))["next"]
        if bool(td["done"].any()):
            break
    env.close()
    print(f"control loop: {steps} steps; reference_action from policy.json's formula vs the env's: "
          f"{worst_formula_error:.1e}")

    # 3. play through the eval protocol: the same numbers as `eval` of the training run
    clips = ["CMU_016_22", "CMU_069_20"]
    results, files, note = play(meta_path.parent, clips=clips, episodes=1, max_steps=args.steps, render=False)
    ev = evaluate_checkpoint(find_checkpoint(run), clips=clips, episodes=1, max_steps=args.steps)
    for name, res in (("play", results), ("eval", ev)):
        o, b = res["overall"], res["baseline"]["overall"]
        print(f"{name}: joint error {o['joint_error_rad']:.4f} rad (control {b['joint_error_rad']:.4f}), "
              f"MPJPE {o['mpjpe_mm']:.1f} mm (control {b['mpjpe_mm']:.1f}), {o['episode_s']:.2f} s survived")
    same = all(results[k] == ev[k] for k in ("overall", "per_clip", "baseline"))
    worst = max(abs(results["per_clip"][c][k] - v) for c in ev["per_clip"] for k, v in ev["per_clip"][c].items()
                if k != "split")
    print(f"play == eval: {same} over {len(clips)} clips, policy and control "
          f"(largest difference {worst:.1e}; ONNX runtimes round float32 differently, TorchScript is exact)")
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- the largest difference to the training network is over real env observations, half of them without
  reference: the export computes the same action as the TorchRL actor behind the env's normaliser and
  residual transform (0 for TorchScript, ~1e-7 for ONNX, float32 rounding).
- the formula error compares policy.json's reference_action recipe with the env's own (float32 vs
  float64 rounding): a robot program can compute that input itself.
- play and eval run the same episodes (each clip from its first frame, deterministic actions); the
  control is the zero-residual policy that only holds the next reference pose. A few smoke iterations
  do not beat it, so these numbers say that deployment is faithful, not that the policy is good."""

if __name__ == "__main__":
    main(parse_args(Args, __doc__))
