"""Rehearse the GPU check on a CPU machine: every step of ``docs/gpu.md`` that needs no GPU.

    python benchmarks/gpu_rehearsal.py [--work /tmp/gpu_rehearsal] [--json OUT.json]    # ~2 min, downloads ~176 MiB

1. ``gpu_carry.py prepare`` for this interpreter's Python version (the same pins, its binaries), into
   ``.device/carry_rehearsal``; 2. ``gpu_carry.py check`` of every part; 3. ``gpu_check.sh`` with that
   carry folder and an empty install target: the install must succeed and the preflight stop with
   "no CUDA" (exit 2); 4. the GPU path under ``python -S`` with only the carried target and this
   interpreter's copies of the image's distributions (``gpu_image_packages.txt``) importable: the
   walker from the slim dm_control, the motions from the stand-in, the env on the carried warp's CPU
   device (host syncs on the trainer's path: 0), the benchmarks' and rsl_rl's imports, and one
   collected trainer batch on the warp backend; every carried module must load from the target.
Prints a table and writes JSON. Not rehearsed: the cp312 binaries, CUDA, the timings.
"""
from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.gpu_carry import WHEELS, _table  # noqa: E402


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def image_site(out: Path) -> int:
    """Links to this interpreter's installed distributions that the GPU image also holds; returns how many."""
    lines = (ROOT / "benchmarks" / "gpu_image_packages.txt").read_text().splitlines()
    image = {_norm(n) for n in lines if n.strip() and not n.startswith("#")}
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    linked = set()
    for dist in md.distributions():
        if _norm(dist.metadata["Name"]) not in image:
            continue
        for f in dist.files or []:
            top = Path(str(f)).parts[0]
            src = Path(dist.locate_file(top))
            if top in linked or top == "__pycache__" or top.startswith("..") or not src.exists():
                continue
            (out / top).symlink_to(src)
            linked.add(top)
    return len(linked)


def probe(site: str) -> dict:
    """Run under ``python -S``: the GPU path on the warp CPU device from the carried ``site``."""
    import importlib.util

    found = {m: importlib.util.find_spec(m) is not None for m in ("glfw", "hoptorch")}
    from benchmarks.env_backend import bench_backend
    from torchrl_mmppo.envs.motions import MotionLibrary
    from torchrl_mmppo.envs.walker import build_walker_model

    out = {"not_importable_as_on_the_image": [m for m, ok in found.items() if not ok],
           "walker_bodies": int(build_walker_model(0.005).model.nbody), "clips": MotionLibrary().num_clips}
    env = bench_backend("warp", "cpu", [2], steps=1, warmup=1, rounds=1, nthread=1, sync_free=True)
    out["host_syncs_per_step"] = env["sizes"]["2"]["host_syncs_per_step"]
    import benchmarks.bench_train  # noqa: F401
    import benchmarks.bench_update  # noqa: F401
    from rsl_rl.algorithms import PPO  # noqa: F401

    from tests.training.conftest import tiny_config
    from torchrl_mmppo.training import StageTrainer

    with tempfile.TemporaryDirectory() as tmp:
        trainer = StageTrainer(tiny_config("env.num_envs=2", "ppo.steps_per_env=2", "env.backend=warp"), 1, tmp)
        batch = next(trainer._batches)
        out["trainer_batch"] = list(batch.batch_size)
        trainer.close()
    carried = {m for _, m, _ in WHEELS}
    origins = {m: getattr(sys.modules.get(m), "__file__", None) for m in carried}
    out["not_from_the_target"] = sorted(m for m, f in origins.items() if not f or not f.startswith(site))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/gpu_rehearsal"))
    parser.add_argument("--carry", type=Path, default=Path(".device/carry_rehearsal"))
    parser.add_argument("--json", default=None)
    parser.add_argument("--probe", default=None, help=argparse.SUPPRESS)  # internal: step 4, under python -S
    args = parser.parse_args(argv)
    if args.probe:
        print(json.dumps(probe(args.probe)))
        return 0
    py = f"{sys.version_info.major}.{sys.version_info.minor}"
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    site, rows, ok = args.work / "site", [], True

    def record(step: str, start: float, passed: bool, outcome: str) -> None:
        nonlocal ok
        ok = ok and passed
        rows.append({"step": step, "passed": passed, "seconds": round(time.perf_counter() - start, 1), "outcome": outcome})

    def run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, **kw)

    start = time.perf_counter()
    proc = run([sys.executable, "benchmarks/gpu_carry.py", "prepare", "--python-version", py, "--dest", str(args.carry),
                "--wheel-dir", f".device/wheels_rehearsal{py}", "--json", str(args.work / "prepare.json")])
    manifest = json.loads((args.work / "prepare.json").read_text()) if proc.returncode == 0 else {}
    record("prepare", start, proc.returncode == 0, f"{len(manifest.get('parts', []))} parts, bundle "
           f"{manifest.get('bundle', {}).get('size', 0) / 2**20:.2f} MiB" if manifest else proc.stderr[-500:])
    start = time.perf_counter()
    proc = run([sys.executable, "benchmarks/gpu_carry.py", "check", "--carry", str(args.carry)])
    record("check", start, proc.returncode == 0, (proc.stdout or proc.stderr).strip()[-300:])
    start = time.perf_counter()
    out_dir = args.work / "out"
    proc = run(["bash", "benchmarks/gpu_check.sh", str(out_dir)],
               env={**os.environ, "CARRY": str(args.carry), "SITE": str(site), "PYTHON": sys.executable})
    steps = json.loads((out_dir / "steps.json").read_text())["steps"] if (out_dir / "steps.json").is_file() else []
    log = (out_dir / "check.log").read_text() if (out_dir / "check.log").is_file() else proc.stderr
    no_cuda = [line for line in log.splitlines() if line.startswith("preflight: no CUDA")]
    record("gpu_check.sh", start, proc.returncode == 2 and bool(no_cuda) and bool(steps) and steps[0]["exit"] == 0,
           f"exit {proc.returncode}; steps {[(s['step'], s['exit']) for s in steps]}; {(no_cuda or ['?'])[0][:120]}")
    start = time.perf_counter()
    links = image_site(args.work / "image_site")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(site), str(args.work / "image_site")])}
    proc = run([sys.executable, "-S", "benchmarks/gpu_rehearsal.py", "--probe", str(site)], env=env, timeout=900)
    result = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else {}
    passed = (proc.returncode == 0 and result["host_syncs_per_step"] == 0 and not result["not_from_the_target"]
              and result["not_importable_as_on_the_image"] == ["glfw", "hoptorch"])
    record("GPU path under python -S", start, passed, json.dumps(result) if result else proc.stderr[-800:])
    print(_table([[r["step"], "ok" if r["passed"] else "FAILED", r["seconds"], r["outcome"]] for r in rows],
                 ["step", "result", "s", "outcome"]))
    print(f"\n(image site: {links} links to this interpreter's copies of the image's distributions)")
    if args.json:
        Path(args.json).write_text(json.dumps({"python": py, "steps": rows}, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
