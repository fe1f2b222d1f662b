"""The recipe study: which settings make the student track whole clips, measured on this machine.

Each *arm* is a named list of config overrides on top of a common base: PPO from random
initialisation on the full-physics (stage-2) env, the four fixed clips of the learning benchmark
(:data:`benchmarks.learning.CLIPS`, 2.5-4.5 s each). Every (arm, seed) trains in chunks of
``--eval-every`` iterations; after each chunk the latest checkpoint is evaluated deterministically
from every clip's first frame to its end (success = the clip's end reached without the
tracking-error termination) and the point (frames, wall time, success, episode length, joint error,
MPJPE) is appended to ``<out>/<arm>_seed<seed>/curve.json``, written atomically. The training run
itself is a normal run folder under ``--runs`` (checkpoints every chunk), so an interrupted study
continues where it stopped: rerun the same command (finished points are kept, the trainer
resumes from its latest checkpoint). ``summary.json`` and ``study.png`` collect every arm.

Run ``python benchmarks/recipe_study.py --arms base256 --seeds 0 1 --iterations 500`` (at
``nice -n 19`` next to other work); ``--list`` prints the arms.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import machine_info, write_json  # noqa: E402
from benchmarks.learning import CLIPS  # noqa: E402

BASE = (
    "stage2.teacher.enabled=false", f"env.clips=[{','.join(CLIPS)}]", "run.progress=false",
    "run.render=false", "env.num_envs=256", "ppo.steps_per_env=32", "ppo.schedule=fixed", "ppo.lr=3e-4",
    "env.nthread=1", "run.update_threads=1",
)
# arm -> overrides on top of BASE (the levers of the study)
ARMS = {
    "base256": (),
    "base64": ("env.num_envs=64",),
    "adaptive_kl": ("ppo.schedule=adaptive", "ppo.desired_kl=0.01", "ppo.min_lr=5e-5"),
    "gamma0.98": ("ppo.gamma=0.98",),
    "epochs2": ("ppo.num_epochs=2",),
}
# arms that start from a preset instead of BASE: arm -> (preset, overrides)
PRESET_ARMS = {
    "walk": ("walk", ()),
    "walk_no_curriculum": ("walk", ("curriculum.enabled=false",)),
    # the assisted floating base: a PD wrench on the root toward the reference, fading out over 300 iterations
    "walk_assist": ("walk", ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=300")),
    # one lever each on top of the preset, first measured at the demo's budget (150 iterations, 1.23M frames)
    "walk_std0.15": ("walk", ("network.actor_kwargs={init_std: 0.15}",)),  # initial action std 0.3 -> 0.15
    "walk_gamma0.98": ("walk", ("ppo.gamma=0.98",)),  # a ~1.5 s horizon at 33 Hz instead of ~0.6 s
    "walk_assist100": ("walk", ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=100")),
    # a looser termination early (0.6), tightened linearly to the env's 0.3 over 100 iterations
    "walk_termination": ("walk", ("curriculum.termination_start=0.6", "curriculum.termination_iterations=100")),
    "walk_epochs10": ("walk", ("ppo.num_epochs=10",)),  # twice the gradient steps per frame
    "walk_lr1e-3": ("walk", ("ppo.lr=1e-3",)),
    "walk_lambda0.98": ("walk", ("ppo.lmbda=0.98",)),  # GAE lambda 0.95 -> 0.98: longer credit, noisier advantages
    "walk_minibatches8": ("walk", ("ppo.num_minibatches=8",)),  # 1024-frame mini-batches, twice the gradient steps
    "walk_no_value_clip": ("walk", ("ppo.clip_value=false",)),  # plain squared value error
    "walk_residual0.5": ("walk", ("env.residual_scale=0.5",)),  # half the residual range around the reference pose
    "walk_reward_scale1": ("walk", ("ppo.reward_scale=1.0",)),  # unscaled rewards in GAE (0.1 by default)
    "walk_entropy0.005": ("walk", ("ppo.entropy_coeff=0.005",)),  # an entropy bonus (summed over the 56 dims), mjlab's value
    "walk_alive0.2": ("walk", ("env.reward_weights={alive: 0.2}",)),  # a survival bonus per step beside CoMic's ~0.4
}
# run-time settings of every arm: two arms share the 2 cores, one thread each
RUNTIME = ("run.progress=false", "run.render=false", "env.nthread=1", "run.update_threads=1")
CURVE = "curve.json"


def arm_config(arm: str, seed: int, iterations: int, eval_every: int, extra=()):
    from torchrl_mmppo.training import make_config

    tail = [f"stage2.iterations={iterations}", f"run.seed={seed}", f"run.checkpoint_interval={eval_every}", *extra]
    if arm in PRESET_ARMS:
        preset, over = PRESET_ARMS[arm]
        overrides = [*RUNTIME, *over, *tail]
        return make_config(preset, overrides=overrides), overrides
    if arm not in ARMS:
        raise SystemExit(f"unknown arm {arm!r}; known: {sorted([*ARMS, *PRESET_ARMS])}")
    overrides = [*BASE, *ARMS[arm], *tail]
    return make_config("quickstart", overrides=overrides), overrides


def _settings(overrides) -> list:
    """The overrides that define an arm's training; its length (``stage2.iterations``) may grow on a rerun."""
    return [o for o in overrides if not o.startswith("stage2.iterations=")]


def run_arm(arm: str, seed: int, args) -> dict:
    """Train (or continue) one (arm, seed), evaluating after every chunk; return its curve record."""
    from torchrl_mmppo.training import CheckpointManager, StageTrainer, evaluate_checkpoint

    cfg, overrides = arm_config(arm, seed, args.iterations, args.eval_every, args.set)
    out = args.out / f"{arm}_seed{seed}"
    run_dir = args.runs / f"{arm}_seed{seed}" / "stage2"
    path = out / CURVE
    record = json.loads(path.read_text()) if path.exists() else None
    if record is None or _settings(record.get("overrides", [])) != _settings(overrides):
        record = {"arm": arm, "seed": seed, "overrides": overrides, "machine": machine_info(),
                  "points": [], "wall_time_s": 0.0}
    resume = CheckpointManager(run_dir / "checkpoints").latest() is not None
    trainer = StageTrainer(cfg, 2, run_dir, resume=resume)
    record["overrides"] = overrides
    done = {p["iteration"] for p in record["points"]}
    try:
        while trainer.iteration < args.iterations:
            t0 = time.perf_counter()
            trainer.train(stop_after=args.eval_every)
            record["wall_time_s"] += time.perf_counter() - t0
            if trainer.iteration in done:
                continue
            ckpt = CheckpointManager(run_dir / "checkpoints").latest()
            ev = evaluate_checkpoint(ckpt, episodes=args.eval_episodes, baseline=False)  # to each clip's end
            record["points"].append({"iteration": trainer.iteration, "frames": trainer.frames,
                                     "train_wall_s": round(record["wall_time_s"], 1),
                                     **ev["overall"], "per_clip": ev["per_clip"]})
            write_json(path, record)
            s = ev["overall"]
            print(f"{arm} seed {seed} it {trainer.iteration} frames {trainer.frames}: success "
                  f"{s['success_rate']:.2f} steps {s['episode_steps']:.0f} mpjpe_l {s['mpjpe_local_mm']:.0f} mm",
                  flush=True)
    finally:
        trainer.close()
    return record


def summarize(records: list[dict]) -> dict:
    arms: dict = {}
    for r in records:
        if not r["points"]:
            continue
        last = r["points"][-1]
        arms.setdefault(r["arm"], {})[str(r["seed"])] = {
            k: last[k] for k in ("iteration", "frames", "train_wall_s", "success_rate", "episode_steps",
                                 "mpjpe_local_mm", "mpjpe_mm", "joint_error_rad")}
    for arm, seeds in arms.items():
        vals = list(seeds.values())
        seeds["mean"] = {k: statistics.fmean(v[k] for v in vals) for k in vals[0]}
    return arms


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    panels = [("frames", "success_rate", "eval success (clip end reached)", 1e-6, "frames (M)"),
              ("frames", "episode_steps", "eval episode length (steps of 0.03 s)", 1e-6, "frames (M)"),
              ("train_wall_s", "success_rate", "eval success vs wall time", 1 / 60, "training wall time (min)")]
    colours = {}
    for ax, (x, y, title, scale, xlabel) in zip(axes, panels):
        for r in records:
            c = colours.setdefault(r["arm"], f"C{len(colours)}")
            pts = r["points"]
            ax.plot([p[x] * scale for p in pts], [p[y] for p in pts], color=c,
                    label=f"{r['arm']} s{r['seed']}", alpha=0.85, linestyle=["-", "--", ":"][r["seed"] % 3])
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(records: list[dict], every: int = 4) -> str:
    """A markdown table of every arm's curve, one row per ``every``-th evaluation point, seeds side by side."""
    rows = ["| arm | frames (M) | training wall time (min) | eval success | eval episode steps | MPJPE root-relative (mm) |",
            "|---|---|---|---|---|---|"]
    by_arm: dict = {}
    for r in records:
        by_arm.setdefault(r["arm"], []).append(r)
    for arm, recs in by_arm.items():
        recs.sort(key=lambda r: r["seed"])
        n = min(len(r["points"]) for r in recs)
        for i in sorted({*range(every - 1, n, every), n - 1}) if n else []:
            pts = [r["points"][i] for r in recs]

            def col(key, fmt, scale=1.0):
                return " / ".join(format(p[key] * scale, fmt) for p in pts)

            rows.append(f"| {arm} | {pts[0]['frames'] / 1e6:.2f} | {col('train_wall_s', '.0f', 1 / 60)} | "
                        f"{col('success_rate', '.2f')} | {col('episode_steps', '.0f')} | {col('mpjpe_local_mm', '.0f')} |")
    return "\n".join(rows)


def _shared_points(records: list[dict], arms: list[str], option: str) -> tuple[dict, list]:
    """Per arm, each seed's points keyed by frames (seeds in order), and the frames every seed of every arm reached."""
    by_arm: dict = {arm: sorted((r for r in records if r["arm"] == arm), key=lambda r: r["seed"]) for arm in arms}
    missing = [arm for arm, recs in by_arm.items() if not recs]
    if missing:
        raise SystemExit(f"{option}: no curve for {missing}; arms with curves: {sorted({r['arm'] for r in records})}")
    points = {arm: [{p["frames"]: p for p in r["points"]} for r in recs] for arm, recs in by_arm.items()}
    return points, sorted(set.intersection(*(set(f) for per_seed in points.values() for f in per_seed)))


def compare(records: list[dict], arms: list[str], every: int = 2) -> str:
    """A markdown table of ``arms`` side by side at the frames they all reached: per arm the success
    of each seed and its mean, then episode steps and MPJPE (seeds ``0 / 1 / ...``)."""
    points, shared = _shared_points(records, arms, "--compare")
    head = "| frames (M) | " + " | ".join(f"{a}: success | mean | steps | MPJPE (mm)" for a in arms) + " |"
    rows = [head, "|---" * (1 + 4 * len(arms)) + "|"]
    for i in sorted({*range(every - 1, len(shared), every), len(shared) - 1}) if shared else []:
        cells = [f"{shared[i] / 1e6:.2f}"]
        for per_seed in points.values():
            pts = [f[shared[i]] for f in per_seed]
            cells += [" / ".join(f"{p['success_rate']:.2f}" for p in pts),
                      f"{statistics.fmean(p['success_rate'] for p in pts):.3f}",
                      " / ".join(f"{p['episode_steps']:.0f}" for p in pts),
                      " / ".join(f"{p['mpjpe_local_mm']:.0f}" for p in pts)]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def levers(records: list[dict], arms: list[str], every: int = 2) -> str:
    """A markdown table of one-lever arms against a base arm (``arms[0]``) at the frames all of them reached:
    one row per arm, the mean over seeds of the eval seconds survived at each shared point (seeds in
    brackets), then at the last shared point the change of that mean against the base, the mean success
    and the mean root-relative MPJPE."""
    points, shared = _shared_points(records, arms, "--levers")
    if not shared:
        raise SystemExit(f"--levers: {arms} share no evaluation point (same frames)")
    at = [shared[i] for i in sorted({*range(every - 1, len(shared), every), len(shared) - 1})]

    def mean(arm, frames, key):
        return statistics.fmean(f[frames][key] for f in points[arm])

    last = at[-1]
    head = ("| arm | " + " | ".join(f"seconds survived at {f / 1e6:.2f}M" for f in at)
            + f" | change at {last / 1e6:.2f}M | success at {last / 1e6:.2f}M | MPJPE root-relative at {last / 1e6:.2f}M (mm) |")
    rows = [head, "|---" * (len(at) + 4) + "|"]
    for arm in arms:
        cells = []
        for f in at:
            seeds = " / ".join(format(per_seed[f]["episode_s"], ".2f") for per_seed in points[arm])
            cells.append(f"{mean(arm, f, 'episode_s'):.2f} ({seeds})")
        change = mean(arm, last, "episode_s") - mean(arms[0], last, "episode_s")
        cells += ["(base)" if arm == arms[0] else f"{change:+.2f} s", f"{mean(arm, last, 'success_rate'):.3f}",
                  f"{mean(arm, last, 'mpjpe_local_mm'):.0f}"]
        rows.append(f"| {arm} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", nargs="+", default=["base256"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--iterations", type=int, default=400)
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--eval-episodes", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/recipe"))
    parser.add_argument("--runs", type=Path, default=Path("runs/recipe"))
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--summary", action="store_true",
                        help="train nothing: rewrite summary.json and study.png from the curves in --out")
    parser.add_argument("--table", action="store_true", help="print the curves so far as a markdown table and stop")
    parser.add_argument("--compare", nargs="+", metavar="ARM",
                        help="print these arms' curves side by side at the frames all reached, and stop")
    parser.add_argument("--levers", nargs="+", metavar="ARM",
                        help="print the first arm (the base) and one-lever arms, a row each, at the frames all reached, and stop")
    args = parser.parse_args(argv)
    if args.list:
        for arm, over in ARMS.items():
            print(f"{arm}: {' '.join(over) or '(base)'}")
        for arm, (preset, over) in PRESET_ARMS.items():
            print(f"{arm}: --preset {preset} {' '.join(over)}")
        return {}
    if args.compare:
        print(compare([json.loads(p.read_text()) for p in sorted(args.out.glob(f"*/{CURVE}"))], args.compare))
        return {}
    if args.levers:
        print(levers([json.loads(p.read_text()) for p in sorted(args.out.glob(f"*/{CURVE}"))], args.levers))
        return {}
    if args.table:
        print(table([json.loads(p.read_text()) for p in sorted(args.out.glob(f"*/{CURVE}"))]))
        return {}
    records = [] if args.summary else [run_arm(arm, seed, args) for arm in args.arms for seed in args.seeds]
    all_records = [json.loads(p.read_text()) for p in sorted(args.out.glob(f"*/{CURVE}"))]
    summary = summarize(all_records)
    write_json(args.out / "summary.json", {"base": list(BASE), "arms": {a: list(ARMS[a]) for a in ARMS},
                                           "preset_arms": {a: [p, *o] for a, (p, o) in PRESET_ARMS.items()},
                                           "final": summary})
    plot(all_records, args.out / "study.png")
    return summary


if __name__ == "__main__":
    main()
