"""report.md says what happened: the learning rate really used, KL against its target, the control row."""
import pytest

from torchrl_mmppo.training.report import (
    MetricsLogger,
    StageReport,
    describe_evaluation,
    make_plots,
    stage_facts,
    write_report,
)

FACTS = dict(iterations=4, frames=8192, wall_time=4.0, min_lr=5e-5, max_lr=1e-2, desired_kl=0.01, schedule="adaptive")


def _rows(lrs, kls=None):
    return [{"iteration": i, "schedule/lr": lr, **({"train/kl": kls[i]} if kls else {})} for i, lr in enumerate(lrs)]


def test_lr_note_says_when_the_schedule_sat_at_a_bound():
    assert stage_facts(_rows([5e-5] * 4), **FACTS)["lr_note"] == "sat at its floor min_lr=5e-05 for all 4 iterations"
    assert stage_facts(_rows([1e-2] * 4), **FACTS)["lr_note"] == "sat at its cap max_lr=0.01 for all 4 iterations"
    moving = stage_facts(_rows([3e-4, 2e-4, 5e-5, 1e-4], [0.02, 0.005, 0.03, 0.01]), **FACTS)
    assert moving["lr_note"] == "moved between 5e-05 and 0.0003; reached min_lr in 1 of 4 iterations"
    assert (moving["lr_first"], moving["lr_last"]) == (3e-4, 1e-4)
    assert moving["kl_median"] == pytest.approx(0.015) and moving["kl_above_target"] == "2 of 4"
    assert moving["frames_per_s"] == 2048.0


def test_lr_note_reads_the_range_each_update_used():
    """The trainer logs the mean lr of an update's steps and their min/max: an lr whose mean is above
    the floor but whose steps touch it did not sit at the floor, and one whose every step is at it did."""
    rows = [{"iteration": i, "schedule/lr": 1e-4, "schedule/lr_min": 5e-5, "schedule/lr_max": 2e-4,
             "train/kl_last": 0.03} for i in range(3)]
    facts = stage_facts(rows, **FACTS)
    assert facts["lr_note"] == "moved between 5e-05 and 0.0002; reached min_lr in 3 of 3 iterations"
    assert (facts["lr_min"], facts["lr_max"]) == (5e-5, 2e-4)
    assert facts["kl_last_median"] == 0.03 and facts["kl_last_above_target"] == "3 of 3"
    floor = [dict(r, **{"schedule/lr": 5e-5, "schedule/lr_max": 5e-5}) for r in rows]
    assert stage_facts(floor, **FACTS)["lr_note"] == "sat at its floor min_lr=5e-05 for all 3 iterations"


def _ev(policy_s, control_s, success=0.0):
    o = {"success_rate": success, "episode_s": policy_s, "full_episode_s": 3.0, "joint_error_rad": 0.07,
         "mpjpe_mm": 290.0, "mpjpe_local_mm": 170.0, "cut_rate": 0.0, "clip_s": 3.15, "episode_steps": policy_s / 0.03,
         "full_episode_steps": 100.0}
    clip = dict(o, split="train")
    b = dict(o, episode_s=control_s, success_rate=0.0)
    return {"overall": o, "per_clip": {"CMU_016_22": clip}, "episodes_per_clip": 2, "max_steps": None,
            "baseline": {"overall": b, "per_clip": {"CMU_016_22": dict(b, split="train")}}}


def test_describe_evaluation_compares_with_the_control():
    assert "the policy survives 0.16 s longer" in describe_evaluation(_ev(1.44, 1.28))
    assert "the policy falls 0.30 s sooner" in describe_evaluation(_ev(1.0, 1.3))
    assert "both last as long" in describe_evaluation(_ev(1.0, 1.0))
    assert describe_evaluation(_ev(3.0, 1.0, success=1.0)).startswith("The policy tracked every clip to its end")
    text = describe_evaluation(_ev(1.44, 1.28))
    assert "reached the clip's end in 0 of 2 evaluation episodes" in text and "of a possible 3.00 s" in text


def test_report_and_plots(tmp_path):
    for stage, lrs in ((1, [5e-5] * 3), (2, [3e-4, 2e-4, 1e-4])):
        log = MetricsLogger(tmp_path / f"stage{stage}", tensorboard=False)
        for i, lr in enumerate(lrs):
            log.log({"schedule/lr": lr, "schedule/lr_min": lr / 2, "schedule/lr_max": lr, "train/kl": 0.02,
                     "train/kl_last": 0.04, "loss/objective": -0.01 * i, "loss/critic": 0.3 - 0.1 * i,
                     "loss/imitation": 12.0 + i}, step=i)
        log.close()
    bounds = {f"stage {s}": {"min_lr": 5e-5, "max_lr": 1e-2, "desired_kl": 0.01} for s in (1, 2)}
    plots = make_plots({f"stage {s}": tmp_path / f"stage{s}" for s in (1, 2)}, tmp_path / "plots", bounds=bounds)
    assert set(plots) == {"lr", "kl", "losses"}
    assert all(p.stat().st_size > 5000 for p in plots.values())
    from torchrl_mmppo.training.report import read_metrics

    stages = [StageReport(f"stage {s} (x)", stage_facts(read_metrics(tmp_path / f"stage{s}" / "metrics.csv"),
                                                        **FACTS), _ev(1.44, 1.28)) for s in (1, 2)]
    path = write_report(tmp_path / "report.md", title="t", summary={"seed": 0}, stages=stages, plots=plots, media={})
    text = path.read_text()
    assert "moved between 2.5e-05 and 5e-05" in text and "moved between 5e-05 and 0.0003" in text
    assert "median 0.02 vs desired_kl 0.01 (above it in 3 of 3 iterations)" in text
    assert "| CMU_016_22 | train | 0.00 | 1.44 / 3.00 (3.15) | 0.070 | 290.0 | 170.0 | 0.00 | 1.28 |" in text
    assert "| stage 1 policy | stage 1 control | stage 2 policy | stage 2 control |" in text
    assert "![lr](plots/lr.png)" in text


def _metrics(success, episode_s, full_s, joint, mpjpe, local, clip_s=None, split=None):
    m = {"success_rate": success, "episode_s": episode_s, "full_episode_s": full_s, "joint_error_rad": joint,
         "mpjpe_mm": mpjpe, "mpjpe_local_mm": local, "cut_rate": 0.0}
    return dict(m, clip_s=clip_s, split=split) if split else m


def test_every_table_cell_is_its_own_column_s_number(tmp_path):
    """Policy and control differ in every number (and the two stages, and the two clips, from each other),
    so a cell that prints another column's value, stage's or clip's shows in the tables."""
    ev1 = {"overall": _metrics(0.25, 1.44, 3.00, 0.071, 291.5, 171.5),
           "per_clip": {"CMU_016_22": _metrics(0.50, 1.50, 3.00, 0.061, 281.0, 161.0, 3.15, "train"),
                        "CMU_038_03": _metrics(0.00, 1.25, 2.50, 0.081, 301.0, 181.0, 2.65, "val")},
           "overall_by_split": {"train": _metrics(0.50, 1.50, 3.00, 0.061, 281.0, 161.0),
                                "val": _metrics(0.00, 1.25, 2.50, 0.081, 301.0, 181.0)},
           "episodes_per_clip": 2, "max_steps": None,
           "baseline": {"overall": _metrics(0.75, 1.28, 3.20, 0.052, 250.5, 160.5),
                        "per_clip": {"CMU_016_22": _metrics(1.00, 2.75, 3.30, 0.041, 241.0, 151.0, 3.45, "train"),
                                     "CMU_038_03": _metrics(0.25, 0.75, 2.60, 0.091, 311.0, 191.0, 2.75, "val")}}}
    ev2 = {"overall": _metrics(0.40, 2.10, 3.40, 0.033, 210.5, 120.5),
           "per_clip": {"CMU_016_22": _metrics(0.40, 2.10, 3.40, 0.033, 210.5, 120.5, 3.55, "train")},
           "episodes_per_clip": 5, "max_steps": 90,
           "baseline": {"overall": _metrics(0.60, 1.90, 3.60, 0.044, 220.5, 130.5),
                        "per_clip": {"CMU_016_22": _metrics(0.60, 1.90, 3.60, 0.044, 220.5, 130.5, 3.75, "train")}}}
    facts = stage_facts(_rows([3e-4, 2e-4]), **FACTS)
    stages = [StageReport("stage 1 (fixed base, PPO)", facts, ev1), StageReport("stage 2 (floating base)", facts, ev2)]
    lines = write_report(tmp_path / "report.md", title="t", summary={}, stages=stages, plots={},
                         media={}).read_text().split("\n")
    evaluation = [
        "| | stage 1 policy | stage 1 control | stage 2 policy | stage 2 control |",
        "|---|---|---|---|---|",
        "| success (clip end reached) | 0.25 | 0.75 | 0.40 | 0.60 |",
        "| episode s | 1.44 | 1.28 | 2.10 | 1.90 |",
        "| possible episode s | 3.00 | 3.20 | 3.40 | 3.60 |",
        "| joint error (rad) | 0.071 | 0.052 | 0.033 | 0.044 |",
        "| MPJPE global (mm) | 291.5 | 250.5 | 210.5 | 220.5 |",
        "| MPJPE root-relative (mm) | 171.5 | 160.5 | 120.5 | 130.5 |",
    ]
    start = lines.index(evaluation[0])
    assert lines[start:start + len(evaluation)] == evaluation
    header = ("| clip | split | success | episode s / possible s (clip s) | joint error (rad) | MPJPE (mm) | "
              "root-rel. MPJPE (mm) | control success | control episode s |")
    per_clip_1 = [
        "| CMU_016_22 | train | 0.50 | 1.50 / 3.00 (3.15) | 0.061 | 281.0 | 161.0 | 1.00 | 2.75 |",
        "| CMU_038_03 | val | 0.00 | 1.25 / 2.50 (2.65) | 0.081 | 301.0 | 181.0 | 0.25 | 0.75 |",
        "| **all train** | | 0.50 | 1.50 / 3.00 | 0.061 | 281.0 | 161.0 | | |",
        "| **all val** | | 0.00 | 1.25 / 2.50 | 0.081 | 301.0 | 181.0 | | |",
    ]
    per_clip_2 = ["| CMU_016_22 | train | 0.40 | 2.10 / 3.40 (3.55) | 0.033 | 210.5 | 120.5 | 0.60 | 1.90 |"]
    for title, rows in (("### stage 1 (fixed base, PPO): per clip (2 episode(s) per clip, to each clip's end)", per_clip_1),
                        ("### stage 2 (floating base): per clip (5 episode(s) per clip, at most 90 steps)", per_clip_2)):
        at = lines.index(title)
        assert lines[at + 2:at + 4 + len(rows)] == [header, "|---|---|---|---|---|---|---|---|---|", *rows]
        assert lines[at + 4 + len(rows)] == ""  # the table ends there
