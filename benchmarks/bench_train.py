"""End-to-end training throughput: frames/s of the trainer, split into collection, learner and other.

Runs the trainer's two stages (:class:`~torchrl_mmppo.training.StageTrainer`) at the default
configuration (preset ``clips36``, the demo before 2026-12-22: 64 humanoids x 32 steps = 2048 frames per iteration, MLP
networks, 5 epochs x 4 mini-batches; stage 2 = DAgger-MMPPO initialised from stage 1), for a short
budget of iterations per stage, and splits each iteration's wall time with the trainer's own timers:

* ``collect``: ``perf/collect_s`` of the trainer's metrics (the TorchRL ``Collector`` stepping the
  batched env with the policy, plus in stage 2 the DAgger network, and the normaliser sync);
* ``update``: ``perf/update_s``, the trainer's mini-batch loop: PPO / MMPPO loss, DAgger LoRA
  term, optimisers (run with ``run.update_threads`` torch threads, by default every core);
* ``learner_other``: the rest of the iteration (``perf/iteration_s`` minus the two above): GAE,
  advantage normalisation, episode metrics, schedules, policy weight sync;
* ``other``: wall time outside the iterations (metrics logging, checkpoints).

The learner is ``update + learner_other``; target: at most 30% of the wall time. The first
``--skip`` iterations of each stage (collector start-up, first resets) are left out of the split.

Run ``python benchmarks/bench_train.py --json benchmarks/results/bench_train.json`` (about 3 minutes
on 2 cores with the default 12 iterations per stage); ``--iterations N`` sets the budget, ``--quick``
a seconds-long smoke run, ``--set KEY=VALUE`` any trainer override (e.g. ``network.backbone=transformer``).

``--profiles dm_control fast_noself`` times the same run once per physics profile
(``env.physics_profile``), ``--rounds`` times each, interleaved, and reports each stage's frames/s
per profile and its ratio to the first profile's, measured in the one run: the factor that turns a
curve's training wall time under one profile into the other's on this machine, e.g.
``python benchmarks/bench_train.py --preset walk --profiles dm_control fast_noself --set env.nthread=1
--set run.update_threads=1 --iterations 6 --json benchmarks/results/bench_train_profiles.json``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import format_table, load_average, machine_info, report  # noqa: E402

LEARNER_TARGET = 0.30
PHASES = ("collect", "update", "learner_other", "other")


def _stage_split(rows: list[dict], wall_s: float, skip: int) -> dict:
    if len(rows) <= skip:
        raise ValueError(f"need more than --skip={skip} iterations, got {len(rows)}")
    iter_all = sum(r["perf/iteration_s"] for r in rows)
    kept = rows[skip:]
    collect = sum(r["perf/collect_s"] for r in kept)
    update = sum(r["perf/update_s"] for r in kept)
    iteration = sum(r["perf/iteration_s"] for r in kept)
    # wall time outside the iterations, pro rata to the kept iterations
    other = max(0.0, wall_s - iter_all) * len(kept) / len(rows)
    seconds = {"collect": collect, "update": update, "learner_other": iteration - collect - update, "other": other}
    total = sum(seconds.values())
    frames = sum(r["frames"] - (rows[i - 1]["frames"] if i else 0) for i, r in enumerate(rows) if i >= skip)
    learner = seconds["update"] + seconds["learner_other"]
    return {
        "iterations_timed": len(kept),
        "iterations_skipped": skip,
        "frames_timed": int(frames),
        "frames_per_s": frames / total,
        "seconds": seconds,
        "fractions": {k: v / total for k, v in seconds.items()},
        "learner_fraction": learner / total,
        "learner_seconds_per_1k_frames": learner / frames * 1000.0,
        "collect_seconds_per_1k_frames": seconds["collect"] / frames * 1000.0,
    }


def run(preset: str, iterations: int, overrides: list[str], skip: int, out: Path, config: Path | None = None) -> dict:
    """Train both stages for ``iterations`` each under ``out`` (``config``: a YAML file applied over the preset); return the JSON payload."""
    from torchrl_mmppo.training import StageTrainer, make_config
    from torchrl_mmppo.training.report import read_metrics

    load_start = load_average()
    cfg = make_config(preset, yaml_path=config, overrides=[f"iterations={iterations}", "run.progress=false",
                                         f"run.checkpoint_interval={iterations}", *overrides])
    stages = {}
    for stage in (1, 2):
        directory = out / f"stage{stage}"
        init_from = out / "stage1" if stage == 2 else None
        build_start = time.perf_counter()
        trainer = StageTrainer(cfg, stage, directory, init_from=init_from)
        build_s = time.perf_counter() - build_start
        start = time.perf_counter()
        try:
            trainer.train()
        finally:
            trainer.close()
        wall = time.perf_counter() - start
        rows = read_metrics(directory / "metrics.csv")
        split = _stage_split(rows, wall, skip)
        split["build_s"] = build_s
        split["frames_per_iteration"] = cfg.stage(stage).env.num_envs * cfg.stage(stage).ppo.steps_per_env
        stages[f"stage{stage}"] = split
    s1, s2 = cfg.stage1, cfg.stage2
    return {
        "stages": stages,
        "target": {
            "learner_fraction_max": LEARNER_TARGET,
            "met": {name: s["learner_fraction"] <= LEARNER_TARGET for name, s in stages.items()},
        },
        "machine": machine_info(load_start),
        "config": {
            "preset": preset, "config_file": None if config is None else str(config),
            "iterations_per_stage": iterations, "overrides": overrides, "device": str(trainer.device),
            "backbone": cfg.network.backbone, "precision": cfg.run.precision,
            "num_threads": cfg.run.num_threads, "update_threads": trainer.update_threads, "env_nthread": s1.env.nthread, "num_envs": s1.env.num_envs,
            "physics_profile": s1.env.physics_profile,
            "steps_per_env": s1.ppo.steps_per_env, "epochs": s1.ppo.num_epochs,
            "minibatches": s1.ppo.num_minibatches, "schedule": s1.ppo.schedule,
            "stage2_teacher_apply_interval": s2.teacher.teacher_apply_interval,
            "stage2_teacher_update_interval": s2.teacher.teacher_update_interval,
        },
    }


def format_result(result: dict) -> str:
    rows = []
    for name, s in result["stages"].items():
        f = s["fractions"]
        rows.append([name, f"{s['frames_per_s']:.0f}", f"{100 * f['collect']:.1f}%", f"{100 * f['update']:.1f}%",
                     f"{100 * f['learner_other']:.1f}%", f"{100 * f['other']:.1f}%",
                     f"{100 * s['learner_fraction']:.1f}%", s["iterations_timed"]])
    header = ["stage", "frames/s", "collect", "update", "learner other", "other", "learner", "iterations"]
    m = result["machine"]
    return (format_table(header, rows)
            + f"\n\nlearner target <= {100 * LEARNER_TARGET:.0f}% of wall time; {m['cpu']}, {m['cpu_count']} cores, "
              f"torch threads {m['torch_threads']}, load {m['load_average_1_5_15']}")


def run_profiles(preset: str, iterations: int, overrides: list[str], skip: int, out: Path, profiles: list[str],
                 rounds: int = 1, config: Path | None = None) -> dict:
    """:func:`run` once per physics profile and round (interleaved, so a change of load hits every
    profile alike); each stage's median frames/s per profile and its ratio to ``profiles[0]``'s."""
    import statistics

    from torchrl_mmppo.envs.physics.profiles import PHYSICS_PROFILES

    unknown = [p for p in profiles if p not in PHYSICS_PROFILES]
    if unknown:
        raise SystemExit(f"--profiles: unknown physics profiles {unknown}; known: {sorted(PHYSICS_PROFILES)}")
    load_start = load_average()
    runs = {p: [] for p in profiles}
    for r in range(rounds):
        for p in profiles:
            runs[p].append(run(preset, iterations, [*overrides, f"env.physics_profile={p}"], skip,
                               out / f"round{r}_{p}", config=config))
    fps = {p: {stage: statistics.median(x["stages"][stage]["frames_per_s"] for x in runs[p])
               for stage in runs[p][0]["stages"]} for p in profiles}
    return {
        "frames_per_s": fps,
        "ratio_to_first": {p: {stage: v / fps[profiles[0]][stage] for stage, v in fps[p].items()} for p in profiles},
        "rounds": {p: [{"physics_profile": x["config"]["physics_profile"], "stages": x["stages"]} for x in runs[p]]
                   for p in profiles},
        "machine": machine_info(load_start),
        "config": {**runs[profiles[0]][0]["config"], "profiles": profiles, "rounds": rounds},
    }


def format_profiles(result: dict) -> str:
    first = result["config"]["profiles"][0]
    rows = [[p, *(f"{v:.0f} ({result['ratio_to_first'][p][stage]:.2f}x)" for stage, v in stages.items())]
            for p, stages in result["frames_per_s"].items()]
    m = result["machine"]
    return (format_table(["profile", *(f"{s} frames/s (to {first})" for s in result["frames_per_s"][first])], rows)
            + f"\n\n{m['cpu']}, {m['cpu_count']} cores, load {m['load_average_1_5_15']}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results to this JSON file")
    parser.add_argument("--iterations", type=int, default=12, help="iterations per stage (the budget)")
    parser.add_argument("--skip", type=int, default=2, help="warm-up iterations per stage left out of the split")
    parser.add_argument("--preset", default="clips36")
    parser.add_argument("--quick", action="store_true", help="smoke preset, 3 iterations per stage, skip 1")
    parser.add_argument("--config", type=Path, default=None, help="a YAML config applied over the preset (e.g. configs/gpu.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    parser.add_argument("--profiles", nargs="+", default=None, metavar="PROFILE",
                        help="time the run once per physics profile; ratios to the first")
    parser.add_argument("--rounds", type=int, default=1, help="with --profiles: runs per profile, interleaved")
    args = parser.parse_args(argv)
    preset, iterations, skip = args.preset, args.iterations, args.skip
    if args.quick:
        preset, iterations, skip = "smoke", 3, 1
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        out = args.out if args.out is not None else Path(tmp)
        if args.profiles:
            result = run_profiles(preset, iterations, args.overrides, skip, out, args.profiles, args.rounds,
                                  config=args.config)
            return report(result, args.json, format_profiles(result))
        result = run(preset, iterations, args.overrides, skip, out, config=args.config)
    return report(result, args.json, format_result(result))


if __name__ == "__main__":
    main()
