"""The GPU check's carry-and-install procedure and its budget, checked on the CPU without downloads
(``benchmarks/gpu_carry.py``, ``gpu_preflight.py``, ``gpu_check.sh``; procedure in ``docs/gpu.md``)."""
import hashlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

from benchmarks import gpu_carry
from benchmarks.gpu_carry import CarryError, check_parts, pack, rejoin, split_file, write_wheel

ROOT = Path(__file__).resolve().parent.parent


def _script(name: str, *args: str, env: dict | None = None, runner=(sys.executable,)) -> subprocess.CompletedProcess:
    return subprocess.run([*runner, str(ROOT / "benchmarks" / name), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**os.environ, **(env or {})})


def _tiny_wheels(folder: Path) -> list[dict]:
    """Two small pure-python wheels, as entries for :func:`pack`."""
    out = []
    for name in ("alpha_pkg", "beta_pkg"):
        files = {f"{name}/__init__.py": f"VALUE = {name!r}\n".encode(), f"{name}/data.bin": os.urandom(3000)}
        path = write_wheel(folder, name, "1.0", files, f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
        out.append({"requirement": f"{name}==1.0", "module": name, "why": "test", "path": path})
    return out


def test_split_and_rejoin_give_back_the_same_bytes(tmp_path):
    data = os.urandom(10_000)
    (tmp_path / "blob").write_bytes(data)
    parts = split_file(tmp_path / "blob", 3000, tmp_path / "carry")
    assert [p["size"] for p in parts] == [3000, 3000, 3000, 1000]
    assert [p["path"] for p in parts] == [f"call{k}/blob.part-{k}" for k in (1, 2, 3, 4)]
    manifest = {"bundle": {"name": "blob", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()},
                "parts": parts}
    assert check_parts(manifest, tmp_path / "carry") == []
    assert rejoin(manifest, tmp_path / "carry", tmp_path / "out").read_bytes() == data


def test_a_corrupted_or_missing_part_is_refused_by_name(tmp_path):
    manifest = pack(_tiny_wheels(tmp_path / "wheels"), tmp_path / "carry", 2000, tree=0)
    assert len(manifest["parts"]) >= 3
    part2 = tmp_path / "carry" / manifest["parts"][1]["path"]
    corrupted = bytearray(part2.read_bytes())
    corrupted[10] ^= 0xFF
    part2.write_bytes(bytes(corrupted))
    (tmp_path / "carry" / manifest["parts"][2]["path"]).unlink()
    problems = check_parts(manifest, tmp_path / "carry")
    assert len(problems) == 2
    assert "part 2" in problems[0] and "wrong sha256" in problems[0]
    assert "part 3" in problems[1] and "missing" in problems[1]
    assert check_parts(manifest, tmp_path / "carry", upto=1) == []
    with pytest.raises(CarryError, match="part 2.*back to back"):
        rejoin(manifest, tmp_path / "carry", tmp_path / "out")


def test_check_command_reports_the_calls_that_did_not_arrive(tmp_path):
    manifest = pack(_tiny_wheels(tmp_path / "wheels"), tmp_path / "carry", 2000, tree=0)
    last = len(manifest["parts"])
    (tmp_path / "carry" / manifest["parts"][-1]["path"]).unlink()
    ok = _script("gpu_carry.py", "check", "--carry", str(tmp_path / "carry"), "--call", str(last - 1))
    assert ok.returncode == 0 and f"parts 1..{last - 1} of {last} present" in ok.stdout
    bad = _script("gpu_carry.py", "check", "--carry", str(tmp_path / "carry"))
    assert bad.returncode == 3 and f"part {last} of {last}" in bad.stderr and "back to back" in bad.stderr


def test_pack_refuses_a_part_that_does_not_fit_a_call_beside_the_tree(tmp_path):
    with pytest.raises(CarryError, match="exceeds a call's 64 MiB: pass --part-mib 53"):
        pack(_tiny_wheels(tmp_path / "wheels"), tmp_path / "carry", 55 * gpu_carry.MIB, tree=10 * gpu_carry.MIB)


def test_install_rejoins_verifies_and_installs_into_an_empty_target(tmp_path):
    pack(_tiny_wheels(tmp_path / "wheels"), tmp_path / "carry", 2000, tree=0)
    target = tmp_path / "site"
    result = gpu_carry.install(tmp_path / "carry", target, tmp_path / "scratch")
    assert result["installed"] and sorted(result["wheels"]) == ["alpha_pkg-1.0-py3-none-any.whl",
                                                                "beta_pkg-1.0-py3-none-any.whl"]
    assert (target / "alpha_pkg" / "__init__.py").read_text() == "VALUE = 'alpha_pkg'\n"
    assert (target / "beta_pkg-1.0.dist-info" / "METADATA").is_file()
    again = gpu_carry.install(tmp_path / "carry", target, tmp_path / "scratch")  # a rerun on the warm machine
    assert not again["installed"] and "already installed" in again["reason"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "stray").write_text("x")
    with pytest.raises(CarryError, match="not empty"):
        gpu_carry.install(tmp_path / "carry", other, tmp_path / "scratch")


def test_envpool_standin_holds_exactly_the_files_the_library_reads(tmp_path):
    pytest.importorskip("envpool_assets", reason="the stand-in is built from the installed envpool-assets")
    from packaging.specifiers import SpecifierSet

    import envpool_assets
    from torchrl_mmppo.envs.motions import KNOWN_FILES, assets_dir

    source = Path(envpool_assets.__file__).parent
    wheel = gpu_carry.build_envpool_standin(source, tmp_path)
    assert wheel.name == "envpool_assets-0.4.1+mocap-py3-none-any.whl"
    assert "0.4.1+mocap" in SpecifierSet("==0.4.1")  # the library's pin accepts the stand-in
    data_dir = Path(assets_dir()).relative_to(source.parent).as_posix()  # where motions.py looks
    with zipfile.ZipFile(wheel) as z:
        package = sorted(n for n in z.namelist() if ".dist-info/" not in n)
        assert package == sorted(["envpool_assets/__init__.py", *(f"{data_dir}/{f}" for f in KNOWN_FILES)])
        for fname, known in KNOWN_FILES.items():
            assert hashlib.sha256(z.read(f"{data_dir}/{fname}")).hexdigest() == known.sha256
    assert 5 << 20 < wheel.stat().st_size < 8 << 20


def test_slim_dm_control_drops_only_unread_data_files(tmp_path):
    files = {"dm_control/__init__.py": b"", "dm_control/suite/dog_assets/skin.png": b"x" * 100,
             "dm_control/locomotion/soccer/assets/humanoid/a.msh": b"y", "dm_control/locomotion/soccer/team.py": b"",
             "dm_control/locomotion/walkers/assets/humanoid_CMU.xml": b"<mujoco/>"}
    original = write_wheel(tmp_path / "in", "dm_control", "1.0.52", files,
                           "Metadata-Version: 2.1\nName: dm_control\nVersion: 1.0.52\nRequires-Dist: mujoco\n",
                           {"top_level.txt": b"dm_control\n"})
    slim = gpu_carry.slim_dm_control(original, tmp_path / "out")
    assert slim.name == "dm_control-1.0.52+cmu-py3-none-any.whl"
    with zipfile.ZipFile(slim) as z:
        names = set(z.namelist())
        metadata = z.read("dm_control-1.0.52+cmu.dist-info/METADATA").decode()
    assert {"dm_control/__init__.py", "dm_control/locomotion/soccer/team.py",
            "dm_control/locomotion/walkers/assets/humanoid_CMU.xml",
            "dm_control-1.0.52+cmu.dist-info/top_level.txt"} <= names
    assert not names & {"dm_control/suite/dog_assets/skin.png", "dm_control/locomotion/soccer/assets/humanoid/a.msh"}
    assert "Version: 1.0.52+cmu" in metadata and "Requires-Dist: mujoco" in metadata


def test_carried_wheels_name_one_module_each_and_skip_the_image():
    modules = [m for _, m, _ in gpu_carry.WHEELS]
    assert len(set(modules)) == len(modules)
    assert not set(modules) & set(gpu_carry.IMAGE_MODULES)
    assert "torch" in gpu_carry.IMAGE_MODULES and not any(r.startswith("torch==") for r, _, _ in gpu_carry.WHEELS)


def test_the_check_budget_is_at_most_six_minutes():
    proc = _script("gpu_check.sh", "--budget", runner=("bash",))
    assert proc.returncode == 0, proc.stderr
    rows = dict(line.split()[:2] for line in proc.stdout.strip().splitlines())
    steps = {k: int(v) for k, v in rows.items() if k != "total"}
    assert list(steps) == ["install", "preflight", "warm", "env", "train", "update"]
    assert sum(steps.values()) == int(rows["total"]) <= 360


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where no GPU is visible")
def test_preflight_without_cuda_fails_fast_and_says_so():
    pytest.importorskip("warp", reason="warp-lang missing: pip install 'torchrl-mmppo[gpu]'")
    proc = _script("gpu_preflight.py")
    assert proc.returncode == 2
    assert "preflight: no CUDA" in proc.stderr and "wp.is_cuda_available() is False" in proc.stderr


def test_preflight_without_warp_names_the_install_step():
    code = ("import runpy, sys; sys.modules['warp'] = None; sys.argv = ['gpu_preflight.py'];"
            f"runpy.run_path({str(ROOT / 'benchmarks' / 'gpu_preflight.py')!r}, run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "cannot import warp" in proc.stderr and "gpu_carry.py install --target /tmp/site" in proc.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the stop where no GPU is visible")
def test_gpu_check_installs_then_stops_at_the_preflight_without_cuda(tmp_path):
    pytest.importorskip("warp", reason="warp-lang missing: pip install 'torchrl-mmppo[gpu]'")
    pack(_tiny_wheels(tmp_path / "wheels"), tmp_path / "carry", 2000, tree=0)
    out = tmp_path / "out"
    proc = _script("gpu_check.sh", str(out), runner=("bash",),
                   env={"CARRY": str(tmp_path / "carry"), "SITE": str(tmp_path / "site"), "PYTHON": sys.executable})
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    steps = json.loads((out / "steps.json").read_text())["steps"]
    assert [(s["step"], s["exit"]) for s in steps] == [("install", 0), ("preflight", 2)]
    assert (tmp_path / "site" / "alpha_pkg" / "__init__.py").is_file()
    assert sorted(p.name for p in out.iterdir()) == ["check.log", "install.json", "steps.json"]
    assert "preflight: no CUDA" in (out / "check.log").read_text()


def test_env_backend_writes_after_every_size_and_counts_host_syncs():
    from benchmarks.env_backend import bench_backend

    seen = []
    result = bench_backend("mujoco", "cpu", [2, 3], steps=1, warmup=0, rounds=1, nthread=1, sync_steps=2,
                           on_size=lambda payload: seen.append(list(payload["sizes"])))
    assert seen == [["2"], ["2", "3"]]
    size = result["sizes"]["2"]
    assert size["sync_free"] is False and size["host_syncs_per_step"] >= 1  # the CPU path reads done.any()


def test_env_backend_on_the_trainer_path_reads_nothing_back():
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    from benchmarks.env_backend import bench_backend

    result = bench_backend("warp", "cpu", [2], steps=1, warmup=1, rounds=1, nthread=1, sync_steps=3, sync_free=True)
    size = result["sizes"]["2"]
    assert size["sync_free"] is True
    assert size["host_syncs_per_step"] == 0, size["host_sync_calls"]


def test_warm_up_steps_every_base_mode():
    from benchmarks.env_backend import warm_kernels

    result = warm_kernels("mujoco", "cpu", num_envs=2, steps=1)
    assert list(result["seconds"]) == ["free_base", "fixed_base", "assisted_base"]
    assert all(s > 0 for s in result["seconds"].values())
