"""Learning result: DAgger-MMPPO (stage 1 then stage 2) against PPO from scratch on the stage-2 task.

Each protocol is a study file, ``benchmarks/studies/learning_<protocol>.yaml`` (``learning_quick``
for ``--quick``), run by the study runner ``benchmarks/study.py``; this script keeps the old command
line. Every protocol has two arms on the four benchmark walks (:data:`CLIPS`):

* ``dagger_mmppo``: stage 1 (fixed base, state substitution, PPO), then stage 2 (DAgger-MMPPO:
  student and LoRA DAgger network from the stage-1 actor);
* ``ppo_scratch``: PPO from random initialisation on the stage-2 env (teacher off) for the same
  total frames and networks, so the comparison charges DAgger-MMPPO for its stage-1 frames.

``quickstart`` (the default): the trainer's defaults, 64 x 32 frames per iteration, 150 + 150
iterations against 300, 3 seeds, evaluation capped at 300 steps (about 90 minutes on 2 cores).
``walk``: the walk recipe (256 x 32, fixed lr 3e-4, the failure curriculum) in both stages, 2 seeds,
100 + 575 iterations against 675 (5.53M frames per run), evaluations to each clip's end, one core per
run. The other protocols change the DAgger-MMPPO arm's hand-off alone (their YAML says how):
``walk_ground`` (stage 1 at the reference height), ``walk_assist`` (stage 2 on the assisted
floating base), ``walk_ground_assist`` (both), ``walk_ground_assist_lambda0`` (and lambda_I decays
to 0), its variants ``_norm`` (normaliser hand-off weight 0.01), ``_mse`` (mean-only imitation) and
``_fresh_critic``; ``walk_default_offset`` and ``walk_default_offset_ground_assist_lambda0`` are
``walk`` and ``walk_ground_assist_lambda0`` in the ``default_offset`` action mode (issue 29).

Every run resumes (``--resume`` is accepted and always on): rerun the same command to continue it,
from the points and checkpoints of this runner or of this script before it (``progress.json``).
``--reuse-scratch benchmarks/results/recipe`` takes the ppo_scratch curves from the recipe study's
``walk`` arm (the same run), ``--stage1-from RUNS`` copies each seed's finished stage 1 from another
protocol's run folders, ``--report-only`` trains nothing. Outputs ``study.json`` and ``study.png``
in ``--out`` (default ``benchmarks/results/learning[_<protocol>]``), the curves in
``<out>/<arm>_seed<s>/curve.json``, run folders under ``--runs`` (default ``runs/learning[_<protocol>]``).

Example (the same as ``python benchmarks/study.py learning_walk --arms dagger_mmppo --seeds 0``)::

    python benchmarks/learning.py --protocol walk --arms dagger_mmppo --seeds 0
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import study as runner  # noqa: E402

CLIPS = ("CMU_016_22", "CMU_016_31", "CMU_069_01", "CMU_069_20")
ARMS = ("dagger_mmppo", "ppo_scratch")
PROTOCOLS = sorted(p.stem.removeprefix("learning_") for p in runner.STUDIES.glob("learning_*.yaml")
                   if p.stem != "learning_quick")


def protocol_study(protocol: str, *, quick: bool = False, scale: float = 1.0,
                   reuse_scratch: Path | None = None) -> runner.Study:
    """The study of a protocol (``--quick``: toy sizes), its stages scaled by ``scale``.

    >>> protocol_study("walk").arms["dagger_mmppo"].stage1_iterations
    100
    >>> protocol_study("quickstart", scale=0.5).iterations
    150
    """
    if protocol not in PROTOCOLS:
        raise SystemExit(f"unknown protocol {protocol!r}; known: {PROTOCOLS}")
    study = runner.load_study("learning_quick" if quick else f"learning_{protocol}")
    arms = dict(study.arms)
    if scale != 1.0:
        s1 = max(1, round(arms["dagger_mmppo"].stage1_iterations * scale))
        s2 = max(1, round((study.iterations - arms["dagger_mmppo"].stage1_iterations) * scale))
        arms["dagger_mmppo"] = dataclasses.replace(arms["dagger_mmppo"], stage1_iterations=s1)
        study = dataclasses.replace(study, iterations=s1 + s2)
    if reuse_scratch is not None:
        if Path(reuse_scratch).resolve() != runner.load_study("recipe").out:
            raise SystemExit(f"--reuse-scratch {reuse_scratch}: only the recipe study's folder "
                             f"({runner.load_study('recipe').out}) holds the walk arm this protocol can reuse")
        arms["ppo_scratch"] = dataclasses.replace(arms["ppo_scratch"], reuse="recipe/walk")
    return dataclasses.replace(study, arms=arms)


def _parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="default benchmarks/results/learning[_<protocol>]")
    parser.add_argument("--runs", type=Path, default=None, help="default runs/learning[_<protocol>|_quick]")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="quickstart",
                        help="benchmarks/studies/learning_<protocol>.yaml (see this script's docstring)")
    parser.add_argument("--quick", action="store_true", help="toy sizes, 2 seeds (checks the pipeline)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--scale", type=float, default=1.0, help="multiply both stages' iteration counts")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    parser.add_argument("--resume", action="store_true", help="accepted for old commands: every run resumes")
    parser.add_argument("--reuse-scratch", type=Path, default=None, metavar="STUDY_DIR",
                        help="take the ppo_scratch runs from the recipe study's walk arm (benchmarks/results/recipe)")
    parser.add_argument("--stage1-from", type=Path, default=None, metavar="RUNS_DIR",
                        help="DAgger-MMPPO: copy each seed's finished stage 1 from another protocol's run folders")
    parser.add_argument("--carry", action="store_true",
                        help="keep each run's latest checkpoints beside its curve (<out>/<arm>_seed<s>/resume/)")
    parser.add_argument("--report-only", action="store_true", help="train nothing: tabulate and plot what is stored")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = _parse(argv)
    study = protocol_study(args.protocol, quick=args.quick, scale=args.scale, reuse_scratch=args.reuse_scratch)
    return runner.run_study(study, arms=args.arms, seeds=args.seeds, out=args.out, runs=args.runs,
                            stage1_from=args.stage1_from, carry=args.carry, report_only=args.report_only)


if __name__ == "__main__":
    main()
