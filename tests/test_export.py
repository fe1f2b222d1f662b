"""Export and play: exported policy == the training stack's deterministic action, play == eval, bad input.

The reference ("eager") side never goes through the export code: it is the run's TorchRL actor (or
DAgger network, LoRA unmerged) on a ``make_env`` env, whose own ``VecNormV2`` normalises the
observations and whose own ``ReferenceResidualAction`` turns the residual into the command. A raw
``HumanoidMimicEnv`` built from ``policy.json`` is stepped with the same actions from the same start
states, so both sides see the same real states (with and without reference).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_mmppo._gl import default_headless_gl

default_headless_gl()

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "run.progress=false", "run.num_threads=1", "run.update_threads=1", "run.eval_episodes=0", "run.render=false",
    "iterations=2", "env.num_envs=4", "ppo.steps_per_env=8", "ppo.num_epochs=1", "ppo.num_minibatches=2",
    "env.no_ref_fraction=0.5",
]
BACKBONES = {
    "mlp": ["network.actor_kwargs={hidden_sizes: [32, 32]}", "network.critic_kwargs={hidden_sizes: [32, 32]}"],
    "transformer": ["network.backbone=transformer", "network.actor_kwargs={transformer: cpu}",
                    "network.critic_kwargs={transformer: cpu}"],
    # a reference-free student pi(o): the export takes no ref_observation / ref_mask inputs
    "transformer_noref": ["network.backbone=transformer", "network.actor_kwargs={transformer: cpu, use_reference: false}",
                          "network.critic_kwargs={transformer: cpu}"],
    # the other action modes (transforms/action_modes.py): the command's offset is folded into the export
    "mlp_default_offset": ["network.actor_kwargs={hidden_sizes: [32, 32]}", "network.critic_kwargs={hidden_sizes: [32, 32]}",
                           "env.action_mode=default_offset", "env.action_scale=0.5"],
    "mlp_absolute": ["network.actor_kwargs={hidden_sizes: [32, 32]}", "network.critic_kwargs={hidden_sizes: [32, 32]}",
                     "env.action_mode=absolute"],
}
MODES = {"mlp_default_offset": "default_offset", "mlp_absolute": "absolute"}
TOLERANCE = 1e-5
NUM_ENVS, ROUNDS, STEPS = 16, 2, 4  # 16 envs x 2 rounds x (reset + 3 steps) = 128 observations


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny two-stage run (stage 2 with the LoRA DAgger network) per backbone."""
    from torchrl_mmppo.training import train_run

    torch.set_num_threads(1)
    out = {}
    for name, extra in BACKBONES.items():
        root = tmp_path_factory.mktemp("runs") / name
        train_run(preset="smoke", out=root, overrides=TINY + extra)
        out[name] = root
    return out


@pytest.fixture(scope="module")
def exports(runs, tmp_path_factory):
    """Export folders, made on first use: ``exports(backbone, format, network)``."""
    from torchrl_mmppo.deploy.export import export_policy

    made = {}

    def get(backbone, fmt, network="student"):
        key = (backbone, fmt, network)
        if key not in made:
            out = tmp_path_factory.mktemp("exports") / "_".join(key)
            export_policy(runs[backbone], out, format=fmt, network=network)
            made[key] = out
        return made[key]

    return get


def _needs(fmt):
    if fmt == "onnx":
        pytest.importorskip("onnxscript", reason="ONNX export needs onnx + onnxscript (pip install '.[onnx]')")
        pytest.importorskip("onnxruntime", reason="ONNX parity needs onnxruntime (pip install '.[onnx]')")


def _eager_network(ckpt, network, actor, scfg):
    if network == "student":
        return actor
    from torchrl_mmppo.modules import make_dagger_network
    from torchrl_mmppo.training.checkpoint import CheckpointManager

    t = scfg.teacher
    dagger = make_dagger_network(actor, r=t.lora_r, alpha=t.lora_alpha, dropout=t.lora_dropout)
    dagger.load_state_dict(CheckpointManager.load(ckpt)["dagger"])
    return dagger.eval()  # adapters NOT merged: the export's merge must not change the function


@torch.no_grad()
def _paired_actions(run, export_dir, network):
    """(exported, eager) commands on the same real states of a make_env env and a raw env, and the masks."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mmppo.deploy import ExportedPolicy
    from torchrl_mmppo.deploy.export import EVAL_SEED, find_checkpoint
    from torchrl_mmppo.deploy.playback import make_play_env
    from torchrl_mmppo.training.evaluate import load_policy
    from torchrl_mmppo.transforms.action_modes import ActionMode

    ckpt = find_checkpoint(run)
    policy = ExportedPolicy.load(export_dir)
    env, actor, _, scfg = load_policy(ckpt, num_envs=NUM_ENVS)
    eager_net = _eager_network(ckpt, network, actor, scfg)
    raw = make_play_env(policy.metadata, num_envs=NUM_ENVS, seed=EVAL_SEED)  # load_policy's seed: same auto-resets
    mode = next(t for t in env.transform if isinstance(t, ActionMode))  # the training stack's own action transform
    rng = np.random.default_rng(0)
    n_clips = raw.core.reference.length.shape[0]
    exported, eager, masks = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for r in range(ROUNDS):
            starts = dict(clip_index=rng.integers(0, n_clips, NUM_ENVS), frame_index=rng.integers(0, 20, NUM_ENVS),
                          ref_mask=torch.arange(NUM_ENVS) % 2 == r % 2)
            td, td_raw = env.reset(**starts), raw.reset(**starts)
            for _ in range(STEPS):
                td = eager_net(td)
                key = ("dagger", "action") if network == "dagger" else "action"
                command = mode.inv(td.select(key).rename_key_(key, "action"))["action"].clamp(-1, 1)
                inputs = policy.inputs_from(td_raw, raw.core.reference_action(1))
                exported.append(policy(*inputs))
                eager.append(command)
                masks.append(td_raw["ref_mask"].clone())
                td.set("action", td.get(key))
                td_raw.set("action", command)
                _, td = env.step_and_maybe_reset(td)
                _, td_raw = raw.step_and_maybe_reset(td_raw)
    env.close()
    raw.close()
    return torch.cat(exported), torch.cat(eager), torch.cat(masks), inputs, policy


CASES = [(b, f, "student") for b in ("mlp", "transformer") for f in ("torchscript", "onnx")]
CASES += [("transformer_noref", "onnx", "student")]
CASES += [("mlp", "onnx", "dagger"), ("transformer", "torchscript", "dagger")]
CASES += [(b, "torchscript", "student") for b in MODES] + [("mlp_default_offset", "onnx", "student")]


@pytest.mark.parametrize("backbone,fmt,network", CASES)
def test_exported_policy_matches_the_training_stack(runs, exports, backbone, fmt, network):
    _needs(fmt)
    out = exports(backbone, fmt, network)
    exported, eager, masks, last_inputs, policy = _paired_actions(runs[backbone], out, network)
    assert len(exported) >= 100 and 0 < int(masks.sum()) < len(masks)  # with and without reference
    assert torch.isfinite(exported).all()
    assert (eager.abs() > 1e-3).float().mean() > 0.5  # real commands, not zeros
    for with_ref in (True, False):
        diff = (exported[masks == with_ref] - eager[masks == with_ref]).abs().max()
        assert float(diff) <= TOLERANCE, (with_ref, float(diff))
    full = policy(*last_inputs)  # any batch size, not only the traced one
    for n in (1, 3):
        assert torch.allclose(policy(*[x[:n] for x in last_inputs]), full[:n], atol=1e-6, rtol=0)
    meta = json.loads((out / "policy.json").read_text())
    expected = ["observation", "reference_action"] if backbone.endswith("noref") else \
        ["observation", "ref_observation", "ref_mask", "reference_action"]
    if backbone in MODES:  # no reference action: the offset is a constant of the module, or there is none
        expected = expected[:-1]
    assert [i["name"] for i in meta["inputs"]] == expected
    assert meta["action"]["action_mode"] == MODES.get(backbone, "reference_residual")
    assert meta["parity"]["samples"] >= 100 and meta["parity"]["max_abs_diff"] <= TOLERANCE


def _parameter_names(export_dir: Path, fmt: str) -> list[str]:
    if fmt == "torchscript":
        return list(torch.jit.load(str(export_dir / "policy.pt")).state_dict())
    import onnx

    return [init.name for init in onnx.load(str(export_dir / "policy.onnx")).graph.initializer]


@pytest.mark.parametrize("backbone,fmt", [("mlp", "onnx"), ("transformer", "torchscript")])
def test_dagger_export_has_no_adapter_layers(exports, backbone, fmt):
    _needs(fmt)
    names = _parameter_names(exports(backbone, fmt, "dagger"), fmt)
    assert names and not [n for n in names if "lora" in n.lower()]
    student = _parameter_names(exports(backbone, fmt, "student"), fmt)
    assert len(names) == len(student)  # the same layers as the student: the adapters are folded into them


def test_policy_json_describes_the_inputs(runs, exports):
    from torchrl_mmppo.envs import HumanoidMimicEnv

    meta = json.loads((exports("mlp", "torchscript") / "policy.json").read_text())
    assert [i["name"] for i in meta["inputs"]] == ["observation", "ref_observation", "ref_mask", "reference_action"]
    env = HumanoidMimicEnv(num_envs=2, seed=0)
    td = env.reset(ref_mask=True)
    for spec in meta["inputs"][:2]:
        offset = 0
        for term in spec["terms"]:
            assert term["offset"] == offset and term["size"] == int(np.prod(term["shape"]))
            assert list(td.get(tuple(term["key"])).shape[1:]) == term["shape"]
            offset += term["size"]
        assert spec["shape"] == ["B", offset]
    # the documented reference-action formula, applied to frame t+1 (the first K-slice of the raw reference joints)
    doc = meta["reference_action"]
    q = td["ref_observation", "joints"][:, :56].double().numpy()
    low, high = np.array(doc["low"]), np.array(doc["high"])
    formula = np.clip((2 * q[:, doc["actuator_to_mocap"]] - (high + low)) / (high - low), -1, 1)
    np.testing.assert_allclose(formula, env.core.reference_action(1), atol=1e-12)
    assert meta["source"]["stage"] == 2 and meta["network"] == "student" and meta["format"] == "torchscript"
    env.close()


PLAY_CLIPS = ["CMU_016_22", "CMU_047_01", "CMU_069_20"]


@pytest.mark.parametrize("backbone", list(BACKBONES))
def test_play_reports_what_eval_reports(runs, exports, tmp_path, backbone):
    """TorchScript: the same metrics, bit for bit, policy and zero-residual control; ONNX (other
    kernels, float32 rounding) to 1e-4 relative."""
    from torchrl_mmppo.deploy.export import find_checkpoint
    from torchrl_mmppo.deploy.playback import play
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint

    ev = evaluate_checkpoint(find_checkpoint(runs[backbone]), clips=PLAY_CLIPS, episodes=1, max_steps=20)
    res, files, _ = play(exports(backbone, "torchscript"), clips=PLAY_CLIPS, episodes=1, max_steps=20,
                         render=False, out=tmp_path)
    for key in ("overall", "per_clip", "baseline", "clips", "control_dt", "max_steps", "episodes_per_clip"):
        assert res[key] == ev[key], key
    assert json.loads(files[0].read_text())["overall"] == ev["overall"]
    # an untrained absolute-target policy commands about mid-range on every joint: it falls within ~8 steps
    assert ev["overall"]["episode_steps"] > (5 if backbone == "mlp_absolute" else 10)
    assert ev["overall"] != ev["baseline"]["overall"]
    if backbone == "mlp" and all(_has(m) for m in ("onnxscript", "onnxruntime")):
        res, _, _ = play(exports(backbone, "onnx"), clips=PLAY_CLIPS, episodes=1, max_steps=20, render=False,
                         baseline=False, out=tmp_path / "onnx")
        for clip, values in ev["per_clip"].items():
            for k, v in values.items():
                assert res["per_clip"][clip][k] == (pytest.approx(v, rel=1e-4, abs=1e-6) if k != "split" else v), (clip, k)


def test_play_defaults_are_evals(runs, exports):
    """Without options play uses what `eval RUN` uses: the run's clips and splits, episodes, no step cap."""
    meta = json.loads((exports("mlp", "torchscript") / "policy.json").read_text())
    assert len(meta["eval"]["clips"]) == 36 and set(meta["eval"]["split"].values()) == {"train"}
    assert meta["eval"]["episodes"] == 1 and meta["eval"]["render_clip"] == "CMU_016_22"


def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def test_play_film_strip_equals_render(runs, exports, tmp_path):
    from torchrl_mmppo.envs.render import gl_backend_error

    if gl_backend_error() is not None:
        pytest.skip(f"no off-screen OpenGL: {gl_backend_error()}")
    import imageio.v3 as iio

    from torchrl_mmppo.deploy.export import find_checkpoint
    from torchrl_mmppo.deploy.playback import play
    from torchrl_mmppo.training.evaluate import render_checkpoint

    ref_files, _ = render_checkpoint(find_checkpoint(runs["mlp"]), tmp_path / "render", steps=6)
    _, files, _ = play(exports("mlp", "torchscript"), clips=["CMU_016_22"], episodes=1, max_steps=2, render_steps=6,
                       baseline=False, out=tmp_path / "play")
    strip = [f for f in files if f.suffix == ".png"][0]
    assert strip.name == ref_files[0].name
    assert np.array_equal(iio.imread(strip), iio.imread(ref_files[0]))
    assert [f.suffix for f in files] == [".json", ".png", ref_files[1].suffix] and files[-1].stat().st_size > 0


def test_play_runs_without_training_code(exports):
    """The CLI's play path imports no trainer, loss, collector, config or checkpoint code."""
    export_dir = exports("mlp", "torchscript")
    code = (
        "import sys\n"
        "from torchrl_mmppo.__main__ import main\n"
        f"assert main(['play', {str(export_dir)!r}, '--no-render', '--max-steps', '2', '--clips', 'CMU_016_22']) == 0\n"
        "bad = ('torchrl_mmppo.training', 'torchrl_mmppo.objectives', 'torchrl_mmppo.modules', 'torchrl.objectives',"
        " 'torchrl.trainers', 'torchrl.collectors')\n"
        "print('LOADED', sorted(m for m in sys.modules if m.startswith(bad)))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "LOADED []" in proc.stdout, proc.stdout[-2000:]


def _cli_error(capsys, *argv) -> str:
    from torchrl_mmppo.__main__ import main

    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_bad_input_gives_one_line_errors(runs, exports, tmp_path, capsys, monkeypatch):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "does not exist" in _cli_error(capsys, "export", str(tmp_path / "nope"))
    assert "holds no checkpoint" in _cli_error(capsys, "export", str(empty))
    err = _cli_error(capsys, "export", str(runs["mlp"]), "--stage", "3")
    assert "no stage-3 checkpoint" in err and "--stage 2" in err
    err = _cli_error(capsys, "export", str(runs["mlp"] / "stage1"), "--stage", "2")
    assert "stage-1 checkpoint" in err and "--stage 1" in err
    assert "--format torchscript or --format onnx" in _cli_error(capsys, "export", str(runs["mlp"]), "--format", "tflite")
    assert "student" in _cli_error(capsys, "export", str(runs["mlp"]), "--network", "critic")
    err = _cli_error(capsys, "export", str(runs["mlp"]), "--stage", "1", "--network", "dagger")
    assert "no DAgger network" in err and "--network student" in err
    monkeypatch.setitem(sys.modules, "onnxscript", None)
    err = _cli_error(capsys, "export", str(runs["mlp"]), "--format", "onnx", "--out", str(tmp_path / "x"))
    assert "onnxscript is missing" in err and "pip install" in err
    monkeypatch.undo()
    assert "holds no policy.json" in _cli_error(capsys, "play", str(empty))
    if _has("onnxscript"):
        onnx_dir = exports("mlp", "onnx")
        monkeypatch.setitem(sys.modules, "onnxruntime", None)
        err = _cli_error(capsys, "play", str(onnx_dir), "--no-render", "--clips", "CMU_016_22")
        assert "needs onnxruntime" in err and "pip install" in err
        monkeypatch.undo()
    assert "NOT_A_CLIP" in _cli_error(capsys, "play", str(exports("mlp", "torchscript")), "--clips", "NOT_A_CLIP")
    assert ">= 1" in _cli_error(capsys, "play", str(exports("mlp", "torchscript")), "--episodes", "-2")


class _TwoTerms(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(5, 2)

    def forward(self, q, v):
        return self.linear(torch.cat([q, v], -1))


def _tiny_export(out, fmt):
    """A two-term export written by write_export (no run needed)."""
    from torchrl_mmppo.deploy import DeployedPolicy, InputLayout
    from torchrl_mmppo.deploy.export import write_export

    layout = InputLayout(observation=[(("observation", "q"), (3,)), (("observation", "v"), (2,))], action_dim=2)
    write_export(DeployedPolicy(_TwoTerms(), layout, None).eval(), [torch.zeros(2, 5)], out, format=fmt)
    return out


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
@pytest.mark.parametrize("old_export", [False, True], ids=["embedded_inputs", "older_export"])
def test_consistently_edited_policy_json_is_refused_on_load(tmp_path, capsys, fmt, old_export):
    """Before: `play` on an export whose policy.json had a term's size changed (and the total with it) went
    on to a raw traceback from deep in the policy. An older export without the embedded inputs is checked
    against the module's input widths."""
    _needs(fmt)
    from torchrl_mmppo.deploy import ExportedPolicy
    from torchrl_mmppo.deploy.runtime import ExportError

    out = _tiny_export(tmp_path / "export", fmt)
    if old_export:
        module = out / ("policy.pt" if fmt == "torchscript" else "policy.onnx")
        if fmt == "torchscript":
            torch.jit.load(str(module)).save(str(module))  # saved again without the extra file
        else:
            import onnx

            model = onnx.load(str(module))
            del model.metadata_props[:]
            onnx.save(model, str(module))
    ExportedPolicy.load(out)  # untouched: loads
    meta_path = out / "policy.json"
    meta = json.loads(meta_path.read_text())
    q = meta["inputs"][0]["terms"][0]
    q["shape"], q["size"] = [4], 4
    meta["inputs"][0]["terms"][1]["offset"] = 4
    meta["inputs"][0]["shape"] = ["B", 6]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ExportError) as err:
        ExportedPolicy.load(out)
    assert str(meta_path) in str(err.value) and "export the run again" in str(err.value)
    if old_export:
        assert "input 'observation' has shape ['B', 6] but" in str(err.value) and "takes 5 values" in str(err.value)
    else:
        assert "term ('observation', 'q') of input 'observation' has shape [4]" in str(err.value)
        assert "exported for shape [3]" in str(err.value)
    from torchrl_mmppo.__main__ import main

    assert main(["play", str(out), "--no-render"]) == 2
    line = capsys.readouterr().err.strip()
    assert len(line.splitlines()) == 1 and line.startswith("error: ") and str(meta_path) in line


def test_inconsistent_policy_json_terms_are_named(tmp_path):
    from torchrl_mmppo.deploy import ExportedPolicy
    from torchrl_mmppo.deploy.runtime import ExportError

    out = _tiny_export(tmp_path / "export", "torchscript")
    meta_path = out / "policy.json"
    meta = json.loads(meta_path.read_text())
    meta["inputs"][0]["terms"][1]["size"] = 7
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ExportError, match=r"term \('observation', 'v'\) of input 'observation' has shape \[2\] \(size 2\) "
                                          r"at offset 3, but says size 7 at offset 3"):
        ExportedPolicy.load(out)
    meta_path.write_text("{not json")
    with pytest.raises(ExportError, match="is not valid JSON"):
        ExportedPolicy.load(out)
