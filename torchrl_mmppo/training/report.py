"""Metrics logging (CSV + TensorBoard through TorchRL's loggers), plots and the run's ``report.md``.

:class:`MetricsLogger` fans one dict of scalars per iteration out to TorchRL's
:class:`~torchrl.record.loggers.CSVLogger` (one CSV per scalar under ``csv/scalars``) and
:class:`~torchrl.record.loggers.TensorboardLogger` (``tensorboard/``), and keeps a wide
``metrics.csv`` (one row per iteration, one column per metric) that the plots and the report read.
On resume, rows after the checkpoint's iteration (written by the interrupted run) are dropped.

:func:`make_plots` draws reward, return, tracking error, success, losses (one linear panel per loss),
the learning rate between its bounds, the KL against its target, rho and lambda_I for both stages on
one iteration axis; :func:`write_report` writes ``report.md``: what happened in words (tracked or not,
for how long, against the zero-residual control), the setup, the settings changed on ``--resume``,
per-stage facts (frames, wall time, the learning rate the schedule really used, KL against its target,
teacher coefficients), the evaluation per clip, the plots and the film strips.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> log = MetricsLogger(d)
    >>> log.log({"train/return": 1.0, "train/tracking_error": 0.2}, step=0)
    >>> log.log({"train/return": 2.0, "train/tracking_error": 0.1}, step=1)
    >>> log.close()
    >>> [r["train/return"] for r in read_metrics(d + "/metrics.csv")]
    [1.0, 2.0]
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_mmppo.training.atomic import atomic_write, atomic_write_with

__all__ = ["MetricsLogger", "read_metrics", "make_plots", "write_report", "PLOT_PANELS", "stage_facts",
           "describe_evaluation", "StageReport"]


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a wide ``metrics.csv`` as dicts (``iteration`` int, other columns float; blanks omitted)."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            out: dict[str, float] = {}
            for k, v in row.items():
                if v in ("", None):
                    continue
                out[k] = int(float(v)) if k == "iteration" else float(v)
            rows.append(out)
    return rows


class MetricsLogger:
    """Scalars per iteration to CSVLogger + TensorboardLogger + a wide ``metrics.csv``.

    Args:
        directory: the stage folder; gets ``metrics.csv``, ``csv/`` and ``tensorboard/``.
        resume_iteration: when resuming, the checkpoint's iteration: earlier rows are kept, later dropped.
        tensorboard: also write TensorBoard events.
    """

    def __init__(self, directory: str | Path, *, resume_iteration: int | None = None, tensorboard: bool = True):
        from torchrl.record.loggers import CSVLogger

        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / "metrics.csv"
        self.rows: list[dict[str, float]] = []
        if resume_iteration is not None:
            self.rows = [r for r in read_metrics(self.path) if r["iteration"] <= resume_iteration]
            self._truncate_scalar_csvs(resume_iteration)
        self.csv = CSVLogger(exp_name="csv", log_dir=str(self.directory))
        self.tb = None
        if tensorboard:
            from torchrl.record.loggers import TensorboardLogger

            self.tb = TensorboardLogger(exp_name="tensorboard", log_dir=str(self.directory))

    def _truncate_scalar_csvs(self, iteration: int) -> None:
        folder = self.directory / "csv" / "scalars"
        if not folder.is_dir():
            return
        for path in folder.rglob("*.csv"):
            kept = [line for line in path.read_text().splitlines() if line and int(line.split(",")[0]) <= iteration]
            atomic_write(path, "".join(line + "\n" for line in kept))

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        """Log one iteration's scalars to every sink and rewrite ``metrics.csv``."""
        row = {"iteration": int(step)}
        for name, value in metrics.items():
            value = float(value)
            row[name] = value
            self.csv.log_scalar(name, value, step=step)
            if self.tb is not None:
                self.tb.log_scalar(name, value, step=step)
        self.rows.append(row)
        self._write_wide()

    def _write_wide(self) -> None:
        columns = ["iteration"]
        for row in self.rows:
            columns += [k for k in row if k not in columns]
        lines = [",".join(columns)]
        for row in self.rows:
            lines.append(",".join("" if k not in row else repr(row[k]) for k in columns))
        atomic_write(self.path, "\n".join(lines) + "\n")

    def close(self) -> None:
        if self.tb is not None:
            self.tb.experiment.flush()
            self.tb.experiment.close()
        for fd in self.csv.experiment.files.values():
            fd.close()
        self.csv.experiment.files.clear()



#: panel -> (title, y-axis label, metric keys). ``losses`` draws one sub-panel per loss (linear scales).
PLOT_PANELS: dict[str, tuple[str, str, Sequence[str]]] = {
    "reward": ("Mean step reward (training, env reward)", "reward per control step", ["train/reward"]),
    "return": ("Episode return (episodes finished in the batch)", "sum of step rewards", ["train/episode_return"]),
    "tracking_error": ("Tracking error (comic)", "comic error (termination > threshold)", ["train/tracking_error"]),
    "success": ("Episode success (reached the clip's end)", "fraction of episodes",
                ["train/success_rate", "eval/success_rate"]),
    "losses": ("Losses (per mini-batch mean)", "loss value", ["loss/objective", "loss/critic", "loss/imitation",
                                                                "loss/dagger", "loss/discriminator", "loss/rnd",
                                                                "loss/mirror"]),
    "lr": ("Learning rate (band: min..max within an update)",
           "learning rate (log)", ["schedule/lr"]),
    "kl": ("KL(behaviour || current) (dotted: desired_kl)", "KL (nats, log)", ["train/kl", "train/kl_last"]),
    "teacher": ("Teacher coefficients and root assist scale", "coefficient (dimensionless)",
                ["schedule/rho", "schedule/lambda_I", "schedule/root_assist_scale"]),
}


def _series(stages, key):
    """``[(label, xs, ys)]`` of a metric, stages back to back on one iteration axis."""
    out, offset = [], 0
    for label, rows in stages:
        if not rows:
            continue
        pts = [(offset + r["iteration"], r[key]) for r in rows if key in r and math.isfinite(r[key])]
        if pts:
            xs, ys = zip(*pts)
            out.append((label, xs, ys))
        offset += rows[-1]["iteration"] + 1
    return out


def _stage_starts(stages) -> list[tuple[str, int]]:
    out, offset = [], 0
    for label, rows in stages:
        if rows:
            out.append((label, offset))
            offset += rows[-1]["iteration"] + 1
    return out


def make_plots(stage_dirs: Mapping[str, str | Path], out_dir: str | Path, *,
               bounds: Mapping[str, Mapping[str, float]] | None = None) -> dict[str, Path]:
    """One PNG per panel of :data:`PLOT_PANELS` that has data, stages side by side on one iteration axis.

    ``stage_dirs`` maps a label (``"stage 1"``) to a folder holding ``metrics.csv``. ``bounds`` maps a
    stage label to its ``{"min_lr", "max_lr", "desired_kl"}``, drawn as dotted lines. Returns the panel
    name -> file of every panel written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = [(label, read_metrics(Path(d) / "metrics.csv")) for label, d in stage_dirs.items()]
    starts = _stage_starts(stages)
    ends = {label: start + rows[-1]["iteration"] + 1 for (label, start), (_, rows) in
            zip(starts, [s for s in stages if s[1]])}
    color = {label: f"C{i}" for i, (label, _) in enumerate(stages)}  # one colour per stage in every panel
    written = {}
    for panel, (title, ylabel, keys) in PLOT_PANELS.items():
        drawn = [(key, _series(stages, key)) for key in keys]
        drawn = [(key, series) for key, series in drawn if series]
        if not drawn:
            continue
        if panel == "losses":
            fig = _draw_losses(plt, title, drawn, color, starts)
        else:
            fig = _draw_panel(plt, panel, title, ylabel, drawn, color, starts,
                              stages=stages, ends=ends, bounds=bounds or {})
        fig.tight_layout()
        path = out_dir / f"{panel}.png"
        atomic_write_with(path, lambda f: fig.savefig(f, dpi=90, format="png"))
        written[panel] = path
        plt.close(fig)
    return written


def _decorate(ax, ylabel: str, starts) -> None:
    """The stage boundaries (dashed), the y label and the grid of one panel."""
    for _, start in starts[1:]:
        ax.axvline(start - 0.5, color="grey", lw=0.8, ls="--")
    ax.set_ylabel(ylabel, fontsize=8)
    ax.grid(alpha=0.3)


def _draw_losses(plt, title: str, drawn, color, starts):
    """The losses panel: one row per loss, stages side by side."""
    fig, axes = plt.subplots(len(drawn), 1, figsize=(6, 1.5 + 1.3 * len(drawn)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for ax, (key, series) in zip(axes, drawn):
        for label, xs, ys in series:
            ax.plot(xs, ys, marker="." if len(xs) < 30 else None, label=label, color=color[label])
        _decorate(ax, key.split("/", 1)[-1], starts)
        ax.legend(fontsize=6, loc="upper right")
    axes[0].set_title(title)
    axes[-1].set_xlabel("iteration (stages back to back)")
    return fig


def _draw_panel(plt, panel: str, title: str, ylabel: str, drawn, color, starts, *, stages, ends, bounds):
    """One single-axis panel: its series, the lr band (``lr``) and each stage's bounds (``lr``, ``kl``)."""
    fig, ax = plt.subplots(figsize=(6, 3.4))
    if panel == "lr":  # the range the update's steps used, around their mean
        for (label, xs, lo), (_, _, hi) in zip(_series(stages, "schedule/lr_min"),
                                               _series(stages, "schedule/lr_max")):
            ax.fill_between(xs, lo, hi, color=color[label], alpha=0.2, lw=0, label=f"{label}: min..max")
    for style, (key, series) in zip(("-", "--", ":", "-."), drawn):
        for label, xs, ys in series:
            ax.plot(xs, ys, ls=style, marker="." if len(xs) < 30 else None, color=color[label],
                    label=f"{label}: {key.split('/', 1)[-1]}")
    for label, start in starts:
        b = bounds.get(label, {})
        lines = {"lr": ("min_lr", "max_lr"), "kl": ("desired_kl",)}.get(panel, ())
        for name in lines:
            if name in b:
                ax.hlines(b[name], start, ends[label] - 1, colors="k", linestyles=":", lw=1)
                ax.annotate(f"{name} {b[name]:.2g}", (start, b[name]), fontsize=6, va="bottom")
    if panel in ("lr", "kl"):
        ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel("iteration (stages back to back)")
    _decorate(ax, ylabel, starts)
    ax.legend(fontsize=7)
    return fig


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.3g}"
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def _frac(part: int, whole: int) -> str:
    return f"{part} of {whole}"


@dataclasses.dataclass
class StageReport:
    """What :func:`write_report` says about one stage: its facts and its evaluation.

    Example:
        >>> st = StageReport("stage 1 (fixed base, PPO)", {"iterations": 3, "frames": 384})
        >>> st.evaluation is None
        True
    """

    label: str
    """e.g. ``"stage 2 (floating base, DAgger-MMPPO)"``."""
    facts: dict[str, Any]
    """:func:`stage_facts` of the stage."""
    evaluation: dict[str, Any] | None = None
    """:func:`~torchrl_mmppo.training.evaluate.evaluate_checkpoint`'s result (``None``: not evaluated)."""


def stage_facts(rows: Sequence[Mapping[str, float]], *, iterations: int, frames: int, wall_time: float,
                min_lr: float, max_lr: float, desired_kl: float, schedule: str) -> dict[str, Any]:
    """Facts of one stage from its metrics rows: frames, wall time, the learning rate really used, KL, teacher.

    Example:
        >>> rows = [{"iteration": i, "schedule/lr": 5e-5, "train/kl": 0.02} for i in range(4)]
        >>> f = stage_facts(rows, iterations=4, frames=8192, wall_time=8.0, min_lr=5e-5, max_lr=1e-2,
        ...                 desired_kl=0.01, schedule="adaptive")
        >>> f["lr_note"]
        'sat at its floor min_lr=5e-05 for all 4 iterations'
        >>> f["kl_above_target"]
        '4 of 4'
    """
    facts: dict[str, Any] = {"iterations": iterations, "frames": frames, "wall_time_s": wall_time,
                             "frames_per_s": frames / wall_time if wall_time > 0 else float("nan"),
                             "schedule": schedule, "min_lr": min_lr, "max_lr": max_lr, "desired_kl": desired_kl}
    lrs = [r["schedule/lr"] for r in rows if "schedule/lr" in r]
    if lrs:
        # per iteration: the mean lr of the update's steps, and (when logged) the lowest and highest
        lows = [r.get("schedule/lr_min", r["schedule/lr"]) for r in rows if "schedule/lr" in r]
        highs = [r.get("schedule/lr_max", r["schedule/lr"]) for r in rows if "schedule/lr" in r]
        facts.update(lr_first=lrs[0], lr_last=lrs[-1], lr_min=min(lows), lr_max=max(highs))

        def at(v, values):
            return math.isclose(v, values, rel_tol=1e-6)

        if all(at(lo, min_lr) and at(hi, min_lr) for lo, hi in zip(lows, highs)):
            facts["lr_note"] = f"sat at its floor min_lr={min_lr:.3g} for all {len(lrs)} iterations"
        elif all(at(lo, max_lr) and at(hi, max_lr) for lo, hi in zip(lows, highs)):
            facts["lr_note"] = f"sat at its cap max_lr={max_lr:.3g} for all {len(lrs)} iterations"
        else:
            floor = sum(at(lo, min_lr) for lo in lows)
            facts["lr_note"] = (f"moved between {min(lows):.3g} and {max(highs):.3g}"
                                + (f"; reached min_lr in {_frac(floor, len(lrs))} iterations" if floor else ""))
    kls = [r["train/kl"] for r in rows if "train/kl" in r and math.isfinite(r["train/kl"])]
    if kls:
        facts.update(kl_median=statistics.median(kls),
                     kl_above_target=_frac(sum(k > desired_kl for k in kls), len(kls)))
    lasts = [r["train/kl_last"] for r in rows if "train/kl_last" in r and math.isfinite(r["train/kl_last"])]
    if lasts:
        facts.update(kl_last_median=statistics.median(lasts),
                     kl_last_above_target=_frac(sum(k > desired_kl for k in lasts), len(lasts)))
    for key, name in (("schedule/rho", "rho"), ("schedule/lambda_I", "lambda_I"),
                      ("schedule/root_assist_scale", "root_assist")):
        vals = [r[key] for r in rows if key in r]
        if vals:
            facts[f"{name}_first"], facts[f"{name}_last"] = vals[0], vals[-1]
    for key, name in (("schedule/imitation_applied", "imitation_applied"), ("schedule/dagger_updated", "dagger_updated")):
        vals = [r[key] for r in rows if key in r]
        if vals:
            facts[name] = _frac(int(sum(vals)), len(vals))
    overflows = [r["physics/buffer_overflows"] for r in rows if "physics/buffer_overflows" in r]
    if overflows:  # the warp backend counts the world-steps terminated on a contact/constraint buffer overflow
        facts["buffer_overflows"] = int(sum(overflows))
    n = max(1, len(rows) // 10)
    for key, name in (("train/reward", "reward"), ("train/tracking_error", "tracking_error"),
                      ("train/episode_return", "episode_return"), ("train/success_rate", "train_success")):
        head = [r[key] for r in rows[:n] if key in r]
        tail = [r[key] for r in rows[-n:] if key in r]
        if head and tail:
            facts[f"{name}_first10"], facts[f"{name}_last10"] = sum(head) / len(head), sum(tail) / len(tail)
    return facts


def describe_evaluation(ev: Mapping[str, Any]) -> str:
    """One paragraph in words: did the policy track the clips, for how long, against the zero-residual control.

    Example:
        >>> o = {"success_rate": 0.0, "episode_s": 1.44, "full_episode_s": 3.6, "joint_error_rad": 0.074,
        ...      "mpjpe_local_mm": 175.0, "cut_rate": 0.0}
        >>> b = dict(o, episode_s=1.28, joint_error_rad=0.05, mpjpe_local_mm=160.0)
        >>> print(describe_evaluation({"overall": o, "per_clip": {"a": {}, "b": {}}, "episodes_per_clip": 1,
        ...                            "baseline": {"overall": b}}))  # doctest: +NORMALIZE_WHITESPACE
        The policy reached the clip's end in 0 of 2 evaluation episodes (success 0.00) and stayed up 1.44 s
        of a possible 3.60 s on average (40%). The zero-residual control (holds the next reference pose)
        reached 0.00 and stayed up 1.28 s: the policy survives 0.16 s longer. Joint error 0.074 rad
        (control 0.050), root-relative MPJPE 175 mm (control 160).
    """
    o = ev["overall"]
    n = len(ev["per_clip"]) * int(ev["episodes_per_clip"])
    reached = round(o["success_rate"] * n)
    tracked = "tracked every clip to its end" if reached == n else f"reached the clip's end in {_frac(reached, n)} evaluation episodes"
    text = (f"The policy {tracked} (success {o['success_rate']:.2f}) and stayed up {o['episode_s']:.2f} s of a "
            f"possible {o['full_episode_s']:.2f} s on average ({100 * o['episode_s'] / o['full_episode_s']:.0f}%).")
    if o.get("cut_rate", 0) > 0:
        text += f" {100 * o['cut_rate']:.0f}% of the episodes were cut by the max_steps cap (not successes)."
    b = ev.get("baseline", {}).get("overall")
    if b is not None:
        gap = o["episode_s"] - b["episode_s"]
        verdict = (f"the policy survives {gap:.2f} s longer" if gap > 0.005 else
                   f"the policy falls {-gap:.2f} s sooner" if gap < -0.005 else "both last as long")
        text += (f" The zero-residual control (holds the next reference pose) reached {b['success_rate']:.2f} and "
                 f"stayed up {b['episode_s']:.2f} s: {verdict}. Joint error {o['joint_error_rad']:.3f} rad "
                 f"(control {b['joint_error_rad']:.3f}), root-relative MPJPE {o['mpjpe_local_mm']:.0f} mm "
                 f"(control {b['mpjpe_local_mm']:.0f}).")
        if b["success_rate"] >= o["success_rate"] and abs(gap) <= 0.005:
            text += " Success and survival alone do not separate the policy from the control here; the errors do."
    return text


SUCCESS_MEANING = (
    "**Eval success** is the fraction of evaluation episodes that start at a clip's first frame and reach its "
    "end (the env truncates `ref_steps` frames before the last one) without the tracking error crossing the "
    "termination threshold, with deterministic actions; an episode cut by a `max_steps` cap is not a success. "
    "**Training success** (`train/success_rate`) is the share of the episodes that ended in a batch which ended "
    "by truncation rather than termination: training episodes start at random frames with exploration noise, "
    "so they are shorter than whole clips and the two numbers are not comparable."
)


def _eval_table(stages: Sequence[StageReport]) -> list[str]:
    cols = []
    for st in stages:
        if st.evaluation is None:
            continue
        cols.append((f"{st.label.split(' (')[0]} policy", st.evaluation["overall"]))
        if "baseline" in st.evaluation:
            cols.append((f"{st.label.split(' (')[0]} control", st.evaluation["baseline"]["overall"]))
    if not cols:
        return []
    rows = [("success (clip end reached)", "success_rate", "{:.2f}"), ("episode s", "episode_s", "{:.2f}"),
            ("possible episode s", "full_episode_s", "{:.2f}"), ("joint error (rad)", "joint_error_rad", "{:.3f}"),
            ("MPJPE global (mm)", "mpjpe_mm", "{:.1f}"), ("MPJPE root-relative (mm)", "mpjpe_local_mm", "{:.1f}")]
    lines = ["| | " + " | ".join(c for c, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    for name, key, fmt in rows:
        lines.append(f"| {name} | " + " | ".join(fmt.format(o[key]) for _, o in cols) + " |")
    return lines


def _per_clip_table(ev: Mapping[str, Any]) -> list[str]:
    base = ev.get("baseline", {}).get("per_clip", {})
    lines = ["| clip | split | success | episode s / possible s (clip s) | joint error (rad) | MPJPE (mm) | "
             "root-rel. MPJPE (mm) | control success | control episode s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for clip, m in ev["per_clip"].items():
        b = base.get(clip)
        lines.append(
            f"| {clip} | {m.get('split', '')} | {m['success_rate']:.2f} | {m['episode_s']:.2f} / "
            f"{m['full_episode_s']:.2f} ({m['clip_s']:.2f}) | {m['joint_error_rad']:.3f} | {m['mpjpe_mm']:.1f} | "
            f"{m['mpjpe_local_mm']:.1f} | " + (f"{b['success_rate']:.2f} | {b['episode_s']:.2f} |" if b else "| |"))
    for split, o in ev.get("overall_by_split", {}).items():
        lines.append(f"| **all {split}** | | {o['success_rate']:.2f} | {o['episode_s']:.2f} / {o['full_episode_s']:.2f} | "
                     f"{o['joint_error_rad']:.3f} | {o['mpjpe_mm']:.1f} | {o['mpjpe_local_mm']:.1f} | | |")
    return lines


def _facts_table(stages: Sequence[StageReport]) -> list[str]:
    def lr(f):
        if "lr_first" not in f:
            return ""
        return f"{f['lr_first']:.3g} -> {f['lr_last']:.3g} ({f['lr_note']}; bounds [{f['min_lr']:.3g}, {f['max_lr']:.3g}])"

    def kl(f):
        return f"median {f['kl_median']:.3g} vs desired_kl {f['desired_kl']:.3g} (above it in {f['kl_above_target']} iterations)" \
            if "kl_median" in f else ""

    def kl_last(f):
        return (f"median {f['kl_last_median']:.3g} vs desired_kl {f['desired_kl']:.3g} (above it in "
                f"{f['kl_last_above_target']} iterations)") if "kl_last_median" in f else ""

    def arrow(f, name, fmt="{:.3f}"):
        a, b = f.get(f"{name}_first10"), f.get(f"{name}_last10")
        return "" if a is None else f"{fmt.format(a)} -> {fmt.format(b)}"

    def coef(f, name):
        return "" if f"{name}_first" not in f else f"{f[f'{name}_first']:.3f} -> {f[f'{name}_last']:.3f}"

    rows = [
        ("iterations", lambda f: str(f["iterations"])),
        ("frames", lambda f: f"{f['frames']:,}"),
        ("wall time (s)", lambda f: f"{f['wall_time_s']:.1f}"),
        ("frames per second", lambda f: f"{f['frames_per_s']:.0f}"),
        (f"learning rate used ({'/'.join(sorted({s.facts['schedule'] for s in stages}))} schedule)", lr),
        ("KL to the behaviour policy, mean over an update's mini-batches", kl),
        ("KL after the update's last mini-batch", kl_last),
        ("rho (DAgger target mix)", lambda f: coef(f, "rho")),
        ("lambda_I (imitation weight)", lambda f: coef(f, "lambda_I")),
        ("root assist scale (assisted floating base)", lambda f: coef(f, "root_assist")),
        ("imitation term applied", lambda f: f.get("imitation_applied", "")),
        ("DAgger network updated", lambda f: f.get("dagger_updated", "")),
        ("physics buffer overflows (warp; world-steps terminated)",
         lambda f: f"{f['buffer_overflows']:,}" if "buffer_overflows" in f else ""),
        ("train reward per step, first -> last 10%", lambda f: arrow(f, "reward")),
        ("train tracking error, first -> last 10%", lambda f: arrow(f, "tracking_error")),
        ("train episode return, first -> last 10%", lambda f: arrow(f, "episode_return", "{:.1f}")),
        ("train success (random starts), first -> last 10%", lambda f: arrow(f, "train_success", "{:.2f}")),
    ]
    lines = ["| | " + " | ".join(s.label for s in stages) + " |", "|---|" + "---|" * len(stages)]
    for name, get in rows:
        cells = [get(s.facts) for s in stages]
        if any(cells):
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def write_report(path: str | Path, *, title: str, summary: Mapping[str, Any], stages: Sequence[StageReport],
                 plots: Mapping[str, Path], media: Mapping[str, Path | str | None], notes: Sequence[str] = (),
                 changes: Sequence[tuple[str, str, str]] = ()) -> Path:
    """Write ``report.md`` (see the module docstring); returns its path.

    ``summary`` is the setup table; ``changes`` the settings changed on ``--resume``, ``(where it took
    effect, key, "old -> new")`` each; ``media`` maps a caption to an image path (``None``: missing, with
    the reason in ``notes``).
    """
    path = Path(path)
    root = path.parent
    lines = [f"# {title}", "", "## What happened", ""]
    for st in stages:
        if st.evaluation is not None:
            lines += [f"**{st.label}.** " + describe_evaluation(st.evaluation), ""]
        else:
            lines += [f"**{st.label}.** Not evaluated (run.eval_episodes=0).", ""]
    lines += [SUCCESS_MEANING, "", "## Setup", "", "| setting | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in summary.items()]
    if changes:
        lines += ["", "## Changes on --resume", "",
                  "Settings changed when the run was resumed (`run.json`'s history); each applies from where the run "
                  "resumed (iterations numbered from 0, as in `metrics.csv`).", "",
                  "| from | setting | old -> new |", "|---|---|---|"]
        lines += [f"| {where} | {key} | {change} |" for where, key, change in changes]
    lines += ["", "## Training, per stage", ""] + _facts_table(stages) + [""]
    table = _eval_table(stages)
    if table:
        lines += ["## Evaluation (deterministic actions, each clip from its first frame)", ""] + table + [""]
        for st in stages:
            if st.evaluation is not None:
                ev = st.evaluation
                cap = "to each clip's end" if ev.get("max_steps") is None else f"at most {ev['max_steps']} steps"
                lines += [f"### {st.label}: per clip ({ev['episodes_per_clip']} episode(s) per clip, {cap})", ""]
                lines += _per_clip_table(ev) + [""]
    if plots:
        lines += ["## Training curves", ""]
        for name, p in plots.items():
            lines.append(f"![{name}]({os.path.relpath(p, root)})")
        lines.append("")
    if any(p is not None for p in media.values()):
        lines += ["## Film strips: the agent (solid) beside the reference ghost (translucent, 1 m to the side)", ""]
        for caption, p in media.items():
            if p is not None:
                lines += [f"**{caption}**", "", f"![{caption}]({os.path.relpath(p, root)})", ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    atomic_write(path, "\n".join(lines))
    return path
