"""Metrics logging (CSV + TensorBoard through TorchRL's loggers), plots and the run's ``report.md``.

:class:`MetricsLogger` fans one dict of scalars per iteration out to TorchRL's
:class:`~torchrl.record.loggers.CSVLogger` (one CSV per scalar under ``csv/scalars``) and
:class:`~torchrl.record.loggers.TensorboardLogger` (``tensorboard/``), and keeps a wide
``metrics.csv`` (one row per iteration, one column per metric) that the plots and the report read.
On resume, rows after the checkpoint's iteration (written by the interrupted run) are dropped.

:func:`make_plots` draws reward, return, tracking error, success, losses, learning rate, rho and lambda_I
for both stages on one iteration axis; :func:`write_report` writes ``report.md`` with the final
numbers, the plots and the film strip.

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
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["MetricsLogger", "read_metrics", "make_plots", "write_report", "PLOT_PANELS"]


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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
            _write_text_atomic(path, "".join(line + "\n" for line in kept))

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
        _write_text_atomic(self.path, "\n".join(lines) + "\n")

    def close(self) -> None:
        if self.tb is not None:
            self.tb.experiment.flush()
            self.tb.experiment.close()
        for fd in self.csv.experiment.files.values():
            fd.close()
        self.csv.experiment.files.clear()


PLOT_PANELS: dict[str, tuple[str, Sequence[str]]] = {
    "reward": ("Mean step reward (training, env reward)", ["train/reward"]),
    "return": ("Episode return (episodes finished in the batch)", ["train/episode_return"]),
    "tracking_error": ("Tracking error (comic)", ["train/tracking_error"]),
    "success": ("Episode success (reached clip end)", ["train/success_rate", "eval/success_rate"]),
    "losses": ("Losses", ["loss/objective", "loss/critic", "loss/imitation", "loss/dagger",
                          "loss/discriminator", "loss/rnd", "loss/mirror"]),
    "lr": ("Learning rate", ["schedule/lr"]),
    "teacher": ("Teacher coefficients", ["schedule/rho", "schedule/lambda_I"]),
}


def make_plots(stage_dirs: Mapping[str, str | Path], out_dir: str | Path) -> dict[str, Path]:
    """One PNG per panel of :data:`PLOT_PANELS`, stages side by side on one iteration axis.

    ``stage_dirs`` maps a label (``"stage 1"``) to a folder holding ``metrics.csv``. Returns the panel
    name -> file of every panel that had data.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = [(label, read_metrics(Path(d) / "metrics.csv")) for label, d in stage_dirs.items()]
    written = {}
    for panel, (title, keys) in PLOT_PANELS.items():
        fig, ax = plt.subplots(figsize=(6, 3.4))
        offset, drew = 0, False
        for label, rows in stages:
            if not rows:
                continue
            for key in keys:
                pts = [(offset + r["iteration"], r[key]) for r in rows if key in r and math.isfinite(r[key])]
                if pts:
                    xs, ys = zip(*pts)
                    ax.plot(xs, ys, marker="." if len(xs) < 30 else None, label=f"{label}: {key.split('/', 1)[-1]}")
                    drew = True
            offset += rows[-1]["iteration"] + 1
            if len(stages) > 1:
                ax.axvline(offset - 0.5, color="grey", lw=0.8, ls="--")
        if drew:
            if panel == "losses":
                ax.set_yscale("symlog", linthresh=1e-2)
            ax.set_title(title)
            ax.set_xlabel("iteration (stages back to back)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            fig.tight_layout()
            path = out_dir / f"{panel}.png"
            fig.savefig(path, dpi=90)
            written[panel] = path
        plt.close(fig)
    return written


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_report(path: str | Path, *, title: str, summary: Mapping[str, Any], stage_results: Mapping[str, Mapping[str, Any]],
                 plots: Mapping[str, Path], media: Mapping[str, Path | str | None], notes: Sequence[str] = ()) -> Path:
    """Write ``report.md``: a summary table, per-stage final numbers, the plots and the film strip.

    ``stage_results`` maps a stage label to its final numbers (training and evaluation); ``media`` maps
    a caption to an image path relative-able to the report folder (``None``: missing, with the reason in
    ``notes``).
    """
    path = Path(path)
    root = path.parent
    lines = [f"# {title}", ""]
    lines += ["| setting | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in summary.items()]
    lines.append("")
    if stage_results:
        keys: list[str] = []
        for res in stage_results.values():
            keys += [k for k in res if k not in keys]
        lines += ["## Final numbers", ""]
        lines.append("| metric | " + " | ".join(stage_results) + " |")
        lines.append("|---|" + "---|" * len(stage_results))
        for k in keys:
            lines.append(f"| {k} | " + " | ".join(_fmt(res.get(k, "")) for res in stage_results.values()) + " |")
        lines.append("")
    if plots:
        lines += ["## Training curves", ""]
        for name, p in plots.items():
            lines.append(f"![{name}]({os.path.relpath(p, root)})")
        lines.append("")
    if media:
        lines += ["## Agent (solid) beside the reference (ghost)", ""]
        for caption, p in media.items():
            if p is not None:
                lines += [f"**{caption}**", "", f"![{caption}]({os.path.relpath(p, root)})", ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    _write_text_atomic(path, "\n".join(lines))
    return path
