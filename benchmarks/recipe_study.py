"""The recipe study: which settings make the student track whole clips, measured on this machine.

Its arms are ``benchmarks/studies/recipe.yaml`` (one lever each on the walk preset, or on the
quick-start preset with a fixed lr of 3e-4), PPO from scratch on the full-physics env and the four
benchmark walks, run by the study runner ``benchmarks/study.py``; this script keeps the old command
line and adds the study's own views of the curves (:func:`table`, :func:`compare`, :func:`levers`).
Every (arm, seed) trains in chunks of ``--eval-every`` iterations, each chunk's checkpoint evaluated
to each clip's end, the points in ``<out>/<arm>_seed<seed>/curve.json``; rerun the same command to
continue (``--iterations`` longer extends the arm). ``study.json`` and ``study.png`` collect every arm.

Run ``python benchmarks/recipe_study.py --arms walk_lr1e-3 --seeds 0 1 --iterations 100`` (at
``nice -n 19`` next to other work), the same as ``python benchmarks/study.py recipe --arms walk_lr1e-3
--seeds 0 1 --iterations 100``; ``--list`` prints the arms.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import study as runner  # noqa: E402

CURVE = runner.CURVE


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


def _records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(out.glob(f"*/{CURVE}"))]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", nargs="+", default=["base256"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--iterations", type=int, default=None, help="default: the study's budget (400)")
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--eval-episodes", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/recipe"))
    parser.add_argument("--runs", type=Path, default=Path("runs/recipe"))
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--summary", action="store_true",
                        help="train nothing: rewrite study.json and study.png from the curves in --out")
    parser.add_argument("--table", action="store_true", help="print the curves so far as a markdown table and stop")
    parser.add_argument("--compare", nargs="+", metavar="ARM",
                        help="print these arms' curves side by side at the frames all reached, and stop")
    parser.add_argument("--levers", nargs="+", metavar="ARM",
                        help="print the first arm (the base) and one-lever arms, a row each, at the frames all reached, and stop")
    args = parser.parse_args(argv)
    if args.compare or args.levers or args.table:
        records = _records(args.out)
        print(compare(records, args.compare) if args.compare else levers(records, args.levers) if args.levers
              else table(records))
        return {}
    study = runner.load_study("recipe")
    study = dataclasses.replace(study, eval={**study.eval, "every": args.eval_every, "episodes": args.eval_episodes,
                                             "final_episodes": args.eval_episodes})
    return runner.run_study(study, arms=None if args.summary else args.arms, seeds=args.seeds,
                            iterations=args.iterations, extra=args.set,
                            out=args.out, runs=args.runs, report_only=args.summary, list_only=args.list)


if __name__ == "__main__":
    main()
