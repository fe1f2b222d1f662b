"""Helpers shared by the benchmark scripts: timing, machine description, tables and JSON.

The benchmarks are scripts, not tests: they print a table and, with ``--json PATH``, write the
numbers together with a description of the machine they ran on (CPU, cores, load average, thread
count, library versions) so a reader can judge how comparable two result files are.

Example:
    >>> from benchmarks.common import median_time, format_table
    >>> stats = median_time(lambda: sum(range(1000)), warmup=1, repeats=3)
    >>> sorted(stats)
    ['max_s', 'median_s', 'min_s', 'repeats', 'times_s']
    >>> print(format_table(["name", "value"], [["a", 1.0]]))
    name  value
    ----  -----
    a     1.000
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = [
    "load_average",
    "median_time",
    "interleaved_times",
    "machine_info",
    "format_table",
    "write_json",
    "set_threads",
    "repo_root",
    "synchronized",
]


def repo_root() -> Path:
    """The repository root (the folder holding ``benchmarks/``)."""
    return Path(__file__).resolve().parent.parent


def set_threads(threads: int) -> int:
    """Set torch's intra-op and inter-op thread counts once for the whole process; return it.

    Every variant of a benchmark runs under the same setting, so the comparison is fair.
    """
    import torch

    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:
        # inter-op threads can only be set before the first parallel op; intra-op is what matters here
        pass
    return torch.get_num_threads()


def synchronized(fn: Callable[[], object], device) -> Callable[[], object]:
    """``fn`` followed by a wait for the GPU when ``device`` is CUDA, so wall-clock timings include its work.

    Example:
        >>> synchronized(lambda: 1, "cpu")() is None
        True
    """
    import torch

    device = torch.device(device)

    def call():
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    return call


def median_time(fn: Callable[[], object], *, warmup: int, repeats: int,
                setup: Callable[[], object] | None = None) -> dict:
    """Time ``fn`` with ``warmup`` untimed calls, then ``repeats`` timed calls.

    ``setup`` (untimed) runs before every call, e.g. to restore parameters. Returns the median,
    min, max and all the timed durations in seconds (wall clock, ``time.perf_counter``).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        if setup is not None:
            setup()
        fn()
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return _stats(times)


def _stats(times: list[float]) -> dict:
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "repeats": len(times),
        "times_s": times,
    }


def interleaved_times(fns: dict[str, Callable[[], object]], *, warmup: dict[str, int],
                      repeats: dict[str, int]) -> dict[str, dict]:
    """Time several functions round-robin: round ``r`` runs each function that still needs a repeat once.

    A change of machine load during the measurement then hits every function alike instead of
    whichever happened to run at that moment. Each function first gets its ``warmup`` untimed
    calls. Returns, per name, the same statistics as :func:`median_time`.
    """
    for name, fn in fns.items():
        for _ in range(warmup.get(name, 0)):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(max(repeats.get(name, 1) for name in fns)):
        for name, fn in fns.items():
            if r < repeats.get(name, 1):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
    return {name: _stats(t) for name, t in times.items()}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS does not provide them)."""
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def machine_info(load_at_start: list[float] | None = None) -> dict:
    """Describe the machine and software stack the numbers were measured on.

    ``load_average_1_5_15`` is taken now (the end of a run); pass ``load_at_start`` (from
    :func:`load_average`) to record the load when the measurement began as well.
    """
    import tensordict
    import torch
    import torchrl

    info = {
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
        info["cuda"] = torch.version.cuda
    try:
        import warp

        info["warp"] = warp.config.version
    except ImportError:
        info["warp"] = None
    info["load_average_1_5_15"] = load_average()
    info["load_average_at_start"] = load_at_start
    try:
        from importlib.metadata import version

        info["rsl_rl"] = version("rsl-rl-lib")
    except Exception:  # noqa: BLE001 - rsl_rl is an optional benchmark dependency
        info["rsl_rl"] = None
    return info


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain-text table with left-aligned columns (floats with three decimals)."""
    cells = [[str(h) for h in header]] + [[_cell(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_json(path: str | os.PathLike, payload: dict) -> Path:
    """Write ``payload`` as indented JSON, creating parent folders; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)
    return path


def report(payload: dict, json_path: str | os.PathLike | None, text: str | None = None) -> dict:
    """The end of every benchmark's ``main()``: print its table, write its JSON when asked, return it."""
    if text is not None:
        print(text)
    if json_path:
        print(f"wrote {write_json(json_path, payload)}")
    return payload
