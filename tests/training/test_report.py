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
