"""The stage trainer: exact resume, stage-2 initialisation, auxiliary modules wired in, bf16."""
import copy
import math
import random

import pytest
import torch

from tests.training.conftest import tiny_config
from torchrl_mmppo.training import RunError, StageTrainer
from torchrl_mmppo.transforms.normalize import normalizer_moments


def _params(trainer):
    mods = {"actor": trainer.actor, "critic": trainer.critic}
    if trainer.dagger is not None:
        mods["dagger"] = trainer.dagger
    return {f"{n}.{k}": v.clone() for n, m in mods.items() for k, v in m.state_dict().items()}


def _run(cfg, stage, folder, init_from=None, stop_after=None, resume=False):
    trainer = StageTrainer(cfg, stage, folder, init_from=init_from, resume=resume)
    try:
        trainer.train(stop_after=stop_after)
    finally:
        trainer.close()
    return trainer


@pytest.fixture(scope="module")
def stage1_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("stage1")
    cfg = tiny_config("run.checkpoint_interval=1", "iterations=3")
    return root, _run(cfg, 1, root / "stage1")


def test_resume_matches_uninterrupted_run_exactly(stage1_run, tmp_path):
    """Stage 1: 3 iterations straight == 1 iteration, a fresh process state, resume, 2 more.

    Exact equality (not a tolerance): the resumed run replays the same floating-point operations in
    the same order on one thread, from restored weights, optimiser, normaliser and RNG states.
    """
    _, straight = stage1_run
    cfg = tiny_config("run.checkpoint_interval=1", "iterations=3")
    first = _run(cfg, 1, tmp_path / "stage1", stop_after=1)
    assert first.iteration == 1 and [p.name for p in first.checkpoints.list()] == ["ckpt_00000001.pt"]
    after_one = _params(first)
    torch.manual_seed(1234), random.seed(1234)  # the resumed process starts from other RNG states
    resumed = _run(cfg, 1, tmp_path / "stage1", resume=True)
    assert resumed.iteration == 3
    a, b = _params(straight), _params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    assert any(not torch.equal(after_one[k], b[k]) for k in a), "the resumed run must have trained"
    rows = (tmp_path / "stage1" / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]


def test_stage2_resume_matches_including_dagger(stage1_run, tmp_path):
    root, _ = stage1_run
    cfg = tiny_config("run.checkpoint_interval=1", "iterations=3", "stage2.teacher.teacher_apply_interval=1")
    straight = _run(cfg, 2, tmp_path / "a" / "stage2", init_from=root)
    _run(cfg, 2, tmp_path / "b" / "stage2", init_from=root, stop_after=2)
    torch.manual_seed(99)
    resumed = _run(cfg, 2, tmp_path / "b" / "stage2", init_from=root, resume=True)
    a, b = _params(straight), _params(resumed)
    assert any(k.startswith("dagger.") and "lora" in k for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]


def test_stage2_starts_from_stage1_and_keeps_its_normaliser(stage1_run, tmp_path):
    root, s1 = stage1_run
    cfg = tiny_config()
    trainer = StageTrainer(cfg, 2, tmp_path / "stage2", init_from=root)
    try:
        for (k, v), (k1, v1) in zip(trainer.actor.state_dict().items(), s1.actor.state_dict().items()):
            assert torch.equal(v, v1), k
        assert all(torch.equal(v, s1.critic.state_dict()[k]) for k, v in trainer.critic.state_dict().items())
        base = {k: v for k, v in trainer.dagger.state_dict().items() if "lora" not in k}
        assert base and all(p.data_ptr() not in {q.data_ptr() for q in trainer.actor.parameters()}
                            for p in trainer.dagger.parameters())
        # stage 1's statistics, plus the one reset the collector made at construction (4 envs)
        grown = normalizer_moments(trainer.vecnorm)["count"] - normalizer_moments(s1.vecnorm)["count"]
        assert all(int(c) == 4 for c in grown.values(True, True))
        assert trainer.env.base_env.core.fixed_base is False and s1.env.base_env.core.fixed_base is True
        trainable = [n for n, p in trainer.dagger.named_parameters() if p.requires_grad]
        assert trainable and all("lora" in n for n in trainable)
    finally:
        trainer.close()


def test_normalizer_handoff_weight_scales_how_much_stage1_statistics_weigh(stage1_run, tmp_path):
    """With weight w the stage-1 statistics count floor(w * count) observations: the collector's first reset
    of the 4 envs (mean x) then moves each moment m to m + 4 / (floor(w * c) + 4) * (x - m), where x is
    recovered from the weight-1 start; w = 0 takes the reset's statistics alone."""
    root, s1 = stage1_run
    before = normalizer_moments(s1.vecnorm)
    starts = {}
    for w in (1.0, 0.25, 0.0):
        trainer = StageTrainer(tiny_config(f"stage2.normalizer_handoff_weight={w}"), 2, tmp_path / f"w{w}", init_from=root)
        try:
            starts[w] = normalizer_moments(trainer.vecnorm)
        finally:
            trainer.close()
    checked = 0
    for key in before.keys(True, True):
        if key[0] != "count":
            continue
        c = int(before[key])
        assert int(starts[1.0][key]) == c + 4 and int(starts[0.25][key]) == c // 4 + 4 and int(starts[0.0][key]) == 4
        for moment in ("loc", "var"):
            mkey = (moment, *key[1:])
            m, m1 = before[mkey].double(), starts[1.0][mkey].double()
            reset_mean = m + (m1 - m) * (c + 4) / 4
            for w, n in ((0.25, c // 4), (0.0, 0)):
                expected = m + 4 / (n + 4) * (reset_mean - m)
                torch.testing.assert_close(starts[w][mkey].double(), expected, rtol=1e-4, atol=1e-4)
            checked += 1
    assert checked >= 4
    moved = [k for k in before.keys(True, True) if k[0] == "loc"
             and not torch.allclose(starts[0.25][k], starts[1.0][k], atol=1e-6)]
    assert moved, "a quarter-weight prior must move further toward stage 2's data than the full one"


def test_critic_handoff_false_starts_stage2_with_a_fresh_critic_and_stage1_actor(stage1_run, tmp_path):
    """critic_handoff=false: the actor (and so the DAgger network's base) is stage 1's, the critic is the one a
    stage started without a checkpoint builds from the same seed, not stage 1's; the default hands both off."""
    root, s1 = stage1_run
    stage1 = _params(s1)
    built = {}
    for name, extra, init in (("handoff", (), root), ("fresh", ("stage2.critic_handoff=false",), root),
                              ("scratch", ("stage2.teacher.enabled=false",), None)):
        trainer = StageTrainer(tiny_config(*extra), 2, tmp_path / name, init_from=init)
        try:
            built[name] = _params(trainer)
        finally:
            trainer.close()
    critic = [k for k in stage1 if k.startswith("critic.")]
    actor = [k for k in stage1 if k.startswith("actor.")]
    assert critic and actor
    for k in actor:
        assert torch.equal(built["handoff"][k], stage1[k]) and torch.equal(built["fresh"][k], stage1[k]), k
    for k in critic:
        assert torch.equal(built["handoff"][k], stage1[k]), k
        assert torch.equal(built["fresh"][k], built["scratch"][k]), k
    weights = [k for k in critic if k.endswith("weight")]
    assert weights and all(not torch.equal(built["fresh"][k], stage1[k]) for k in weights)


def test_make_env_copies_the_normalizer_state_it_starts_from(stage1_run):
    """VecNormV2 updates its statistics in place: the state handed to make_env (a checkpoint's, here at
    weight 0.5) must not change while that env collects, and the env's own statistics must."""
    from torchrl_mmppo.training import CheckpointManager
    from torchrl_mmppo.training.components import make_env, weigh_normalizer_state

    root, _ = stage1_run
    state = CheckpointManager.load(CheckpointManager(root / "stage1" / "checkpoints").latest())
    handed = weigh_normalizer_state(state["normalizer"], 0.5)
    before = {k: v.clone() for k, v in handed["_extra_state"].items()}
    assert all(torch.equal(v, state["normalizer"]["_extra_state"][k]) for k, v in before.items() if "count" not in k)
    env = make_env(tiny_config().stage2, seed=3, normalizer_state=handed)
    try:
        env.rollout(3, break_when_any_done=False)
        after = env.transform[0].state_dict()["_extra_state"]
    finally:
        env.close()
    assert all(torch.equal(before[k], handed["_extra_state"][k]) for k in before)
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("loc."))


def _recording(trainer, name, seen):
    inner = getattr(trainer, name)

    def wrapped(*args, **kwargs):
        seen.append((name, torch.get_num_threads()))
        return inner(*args, **kwargs)

    setattr(trainer, name, wrapped)


def test_learner_phase_uses_update_threads_and_collection_num_threads(tmp_path):
    trainer = StageTrainer(tiny_config("run.update_threads=2"), 1, tmp_path / "stage1")
    seen = []
    _recording(trainer, "_collect", seen)
    _recording(trainer, "_update", seen)
    try:
        trainer.train(stop_after=2)
    finally:
        trainer.close()
    assert seen == [("_collect", 1), ("_update", 2)] * 2
    assert torch.get_num_threads() == 1


def test_update_threads_default_shares_the_cores_among_ranks(monkeypatch):
    from torchrl_mmppo.training import threads

    monkeypatch.setattr(threads, "usable_cores", lambda: 16)
    assert threads.learner_threads(None) == 16
    assert threads.learner_threads(None, world_size=3) == 5
    assert threads.learner_threads(None, world_size=32) == 1
    assert threads.learner_threads(2, world_size=4) == 2
    with pytest.raises(ValueError, match="update_threads must be >= 1"):
        threads.learner_threads(0)


def test_stage2_without_init_from_is_a_clear_error(tmp_path):
    with pytest.raises(RunError, match="pass --init-from RUN"):
        StageTrainer(tiny_config(), 2, tmp_path / "stage2")
    with pytest.raises(RunError, match="does not exist"):
        StageTrainer(tiny_config(), 2, tmp_path / "stage2", init_from=tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="no stage-1 checkpoint found"):
        StageTrainer(tiny_config(), 2, tmp_path / "stage2", init_from=tmp_path / "empty")


def test_incompatible_init_from_is_a_clear_error(stage1_run, tmp_path):
    root, _ = stage1_run
    cfg = tiny_config("network.actor_kwargs={hidden_sizes: [16]}")
    with pytest.raises(RunError, match="its actor does not fit this stage's networks"):
        StageTrainer(cfg, 2, tmp_path / "stage2", init_from=root)


def test_amp_rnd_symmetry_and_bf16_wired_in(stage1_run, tmp_path):
    root, _ = stage1_run
    cfg = tiny_config("iterations=1", "amp.enabled=true", "amp.hidden_sizes=[16]", "rnd.enabled=true",
                      "symmetry.augment=true", "symmetry.mirror_loss_coeff=0.1", "run.precision=bf16",
                      "stage2.teacher.teacher_apply_interval=1")
    trainer = StageTrainer(cfg, 2, tmp_path / "stage2", init_from=root)
    try:
        disc_before = [p.clone() for p in trainer.discriminator.parameters()]
        rnd_before = [p.clone() for p in trainer.rnd.predictor_network.parameters()]
        target_before = [p.clone() for p in trainer.rnd.target_network.parameters()]
        metrics = trainer.train()
        for key in ("loss/discriminator", "loss/gradient_penalty", "loss/rnd", "loss/mirror", "loss/imitation",
                    "loss/dagger", "train/style_reward", "train/intrinsic_reward"):
            assert key in metrics and metrics[key] == metrics[key], key  # present and not NaN
        assert any(not torch.equal(a, b) for a, b in zip(disc_before, trainer.discriminator.parameters()))
        assert any(not torch.equal(a, b) for a, b in zip(rnd_before, trainer.rnd.predictor_network.parameters()))
        assert all(torch.equal(a, b) for a, b in zip(target_before, trainer.rnd.target_network.parameters()))
        state = trainer.state_dict()
        assert state["actor"][next(iter(trainer.actor.state_dict()))].dtype == torch.float32
        for key in ("actor", "critic", "normalizer", "optim", "loss", "lr_schedule", "dagger", "dagger_optim",
                    "dagger_loss", "teacher_schedule", "discriminator", "amp_optim", "amp_loss", "style",
                    "amp_generator", "rnd", "rnd_optim", "iteration", "frames", "wall_time", "config"):
            assert key in state, key
    finally:
        trainer.close()


def test_symmetric_normaliser_commutes_with_the_mirror(stage1_run):
    """normalise(mirror(x)) == linear_mirror(normalise(x)) once the statistics are symmetrised.

    The CMU actuator mirror is affine (offset), so the check also covers the offset cancelling.
    """
    from torchrl_mmppo.training.components import make_env
    from torchrl_mmppo.transforms.normalize import get_vecnorm, normalized_mirror, symmetrize_vecnorm

    _, s1 = stage1_run
    env = make_env(tiny_config().stage1, seed=3, normalizer_state=s1.vecnorm.state_dict())
    mirror, vecnorm = env.base_env.mirror, get_vecnorm(env)
    raw = env.base_env.reset()
    before = copy.deepcopy(vecnorm.state_dict())
    symmetrize_vecnorm(vecnorm, mirror)
    vecnorm.freeze()
    try:
        norm_then_mirror = normalized_mirror(mirror).mirror_tensordict(vecnorm._stateful_norm(raw.select(*vecnorm.in_keys)))
        mirror_then_norm = vecnorm._stateful_norm(mirror.mirror_tensordict(raw).select(*vecnorm.in_keys))
    finally:
        vecnorm.unfreeze()
    for key in vecnorm.in_keys:
        torch.testing.assert_close(norm_then_mirror[key], mirror_then_norm[key], rtol=0, atol=1e-5)
    # the raw statistics were not symmetric: without symmetrising the two orders disagree
    vecnorm.load_state_dict(before)
    vecnorm.freeze()
    plain = normalized_mirror(mirror).mirror_tensordict(vecnorm._stateful_norm(raw.select(*vecnorm.in_keys)))
    other = vecnorm._stateful_norm(mirror.mirror_tensordict(raw).select(*vecnorm.in_keys))
    assert max(float((plain[k] - other[k]).abs().max()) for k in vecnorm.in_keys) > 1e-2
    env.close()


@pytest.mark.parametrize("decide", ["minibatch", "iteration"])
def test_logged_lr_is_what_the_update_steps_used(tmp_path, decide):
    """``schedule/lr`` is the mean lr of the update's optimiser steps, with its min and max beside it.

    With the per-mini-batch adaptive rule the lr moves within an update (the KL to the behaviour
    policy is 0 at the first mini-batch, which raises the lr); logging the lr left after the update
    hid that. With one decision per update the lr is constant within it.
    """
    cfg = tiny_config("iterations=2", "ppo.schedule=adaptive", "ppo.lr=1e-3", "ppo.min_lr=1e-4",
                      "ppo.num_epochs=2", "ppo.num_minibatches=2", f"ppo.adaptive_decide={decide}")
    trainer = StageTrainer(cfg, 1, tmp_path / "stage1")
    seen = []
    step = trainer.optim.step

    def spy(*args, **kwargs):
        seen.append(trainer.optim.param_groups[0]["lr"])
        return step(*args, **kwargs)

    trainer.optim.step = spy
    kls = []
    decide_kl = trainer.lr_schedule.step_minibatch

    def spy_kl(kl, *args, **kwargs):
        kls.append(float(kl))
        return decide_kl(kl, *args, **kwargs)

    trainer.lr_schedule.step_minibatch = spy_kl
    try:
        metrics = trainer.train(stop_after=1)
    finally:
        trainer.close()
    assert len(seen) == 4
    assert metrics["schedule/lr"] == pytest.approx(sum(seen) / 4)
    assert (metrics["schedule/lr_min"], metrics["schedule/lr_max"]) == (min(seen), max(seen))
    assert math.isfinite(metrics["train/kl_last"]) and metrics["train/kl_last"] >= 0
    if decide == "minibatch":
        # each step used the lr the rule gave for that mini-batch's KL (measured before the step)
        expected, lr = [], 1e-3
        for kl in kls:
            lr = lr / 1.5 if kl > 0.02 else lr * 1.5 if 0 < kl < 0.005 else lr
            expected.append(min(1e-2, max(1e-4, lr)))
        assert seen == pytest.approx(expected)
        assert kls[0] == 0.0  # the first mini-batch's policy is the behaviour policy
    else:
        assert len(set(seen)) == 1


def test_logged_action_std_is_the_noise_the_batch_was_collected_with(tmp_path):
    """``train/action_std`` is the mean std of the actor that collected the batch: 0.3 (the initial std)
    on the first iteration, then the std the previous update left. (It showed the DAgger imitation term
    holding the student's std at the frozen teacher's through stage 2.)"""
    trainer = StageTrainer(tiny_config("iterations=2"), 1, tmp_path / "stage1")
    try:
        first = trainer.train(stop_after=1)
        log_std = dict(trainer.actor.named_parameters())["module.0.module.scale.state_independent_scale"]
        expected = float(log_std.detach().exp().mean())
        second = trainer.train(stop_after=1)
    finally:
        trainer.close()
    assert first["train/action_std"] == pytest.approx(0.3, rel=1e-6)
    assert expected != pytest.approx(0.3, rel=1e-6)  # the update moved it, so the second value is informative
    assert second["train/action_std"] == pytest.approx(expected, rel=1e-6)


def test_gae_on_collection_values_equals_torchrl_gae_and_mini_batches_are_the_rows(tmp_path):
    from torchrl.objectives.value import GAE

    cfg = tiny_config("env.num_envs=4", "ppo.steps_per_env=16")
    trainer = StageTrainer(cfg, 1, tmp_path / "stage1")
    try:
        batch = trainer._collect()
        assert "state_value" in batch.keys()  # written by the critic in the collector's policy
        fresh = batch.exclude("state_value", ("next", "state_value"))
        with torch.no_grad():
            recomputed = trainer.critic(fresh.select(*trainer.critic.in_keys).clone())["state_value"]
            torch.testing.assert_close(batch["state_value"], recomputed, rtol=0, atol=1e-6)
            p = trainer.scfg.ppo
            ours = trainer.gae(batch.clone())
            theirs = GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=trainer.critic)(fresh.clone())
        for key in ("advantage", "value_target", ("next", "state_value")):
            torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=1e-5)
        # the packed replay buffer hands out exactly the batch's rows
        flat = ours.reshape(-1).exclude("next")
        trainer.replay_buffer.empty()
        trainer.replay_buffer.extend(flat)
        mb = trainer.replay_buffer.sample()
        rows = mb["index"]
        for key in flat.keys(True, True):
            assert torch.equal(mb[key], flat[key][rows]), key
    finally:
        trainer.close()


def test_actor_and_dagger_take_their_mini_batch_input_from_the_packed_block_without_a_copy(stage1_run, tmp_path):
    """The trainer packs the actor's in_keys as one block: the actor's and the DAgger network's MLP input
    is a view of the mini-batch's block (no per-forward concatenation), with the formula's values."""
    from tests.modules.test_concat_once import old_input

    root, _ = stage1_run
    trainer = StageTrainer(tiny_config(), 2, tmp_path / "stage2", init_from=root)
    try:
        batch = trainer.gae(trainer._collect())
        trainer.replay_buffer.empty()
        trainer.replay_buffer.extend(batch.reshape(-1).exclude("next"))
        mb = trainer.replay_buffer.sample()
        for net in (trainer.actor, trainer.dagger):
            mlp = next(m for m in net.modules() if hasattr(m, "flat_input"))
            inputs = [mb[k] for k in net.in_keys]
            x = mlp.flat_input(*inputs)
            assert x.data_ptr() == inputs[0].data_ptr()  # a view of the block, not a copy
            assert torch.equal(x, old_input(mlp, *inputs))
    finally:
        trainer.close()


def test_dagger_input_cache_changes_nothing_but_the_work(stage1_run, tmp_path, monkeypatch):
    """Stage 2 computes the DAgger network's frozen input layer once per update and gives each
    mini-batch its rows: the trained actor, critic and DAgger network are bit-identical to a run
    without the cache, and the cache was used (all but the checked first mini-batch)."""
    from torchrl_mmppo.modules import LoRALinear

    root, _ = stage1_run
    given = []
    take = LoRALinear._take_given_base_output
    monkeypatch.setattr(LoRALinear, "_take_given_base_output", lambda self, x: given.append(1) or take(self, x))
    cfg = tiny_config("iterations=3")
    runs = {}
    for name in ("cached", "plain"):
        trainer = StageTrainer(cfg, 2, tmp_path / name, init_from=root)
        try:
            assert trainer.dagger_input_cache is not None
            if name == "plain":
                trainer.dagger_input_cache = None
            trainer.train()
        finally:
            trainer.close()
        runs[name] = _params(trainer)
    steps = 3 * 2 * 2  # iterations x epochs x mini-batches, a DAgger update on each
    assert len(given) == steps - 1
    assert runs["cached"].keys() == runs["plain"].keys()
    assert all(torch.equal(runs["cached"][k], runs["plain"][k]) for k in runs["plain"])


def _metrics_rows(folder):
    return (folder / "metrics.csv").read_text().splitlines()


def test_checkpoints_do_not_change_the_training(tmp_path):
    """A checkpoint every iteration gives the same run as one at the end: episodes go on through them.

    (Until checkpoints carried the collection state, episodes restarted at every checkpoint, so the
    checkpoint schedule changed the data the policy trained on.)
    """
    often = _run(tiny_config("run.checkpoint_interval=1", "iterations=3"), 1, tmp_path / "often")
    once = _run(tiny_config("run.checkpoint_interval=3", "iterations=3"), 1, tmp_path / "once")
    a, b = _params(often), _params(once)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    drop_timing = lambda rows: [",".join(c for c, h in zip(r.split(","), rows[0].split(",")) if not h.startswith("perf/"))
                                for r in rows]  # noqa: E731
    assert drop_timing(_metrics_rows(tmp_path / "often")) == drop_timing(_metrics_rows(tmp_path / "once"))


def test_resume_continues_the_episodes_in_flight(tmp_path):
    """The resumed run's first batch continues the episodes (same clip, frame and return) it left."""
    cfg = tiny_config("run.checkpoint_interval=1", "iterations=2")
    first = StageTrainer(cfg, 1, tmp_path / "s")
    try:
        first.train(stop_after=1)
        left = first.collector._carrier.clone()
    finally:
        first.close()
    resumed = StageTrainer(cfg, 1, tmp_path / "s", resume=True)
    try:
        carried = resumed.collector._carrier
        for key in ("clip_index", "frame_index", "episode_reward", ("observation", "joint_pos")):
            assert torch.equal(carried.get(key), left.get(key)), key
        assert int(left.get("frame_index").max()) > 0, "the tiny run must have episodes in progress"
    finally:
        resumed.close()


def test_checkpoint_without_collection_state_is_refused_with_the_reason(tmp_path):
    from torchrl_mmppo.training import CheckpointManager

    cfg = tiny_config("run.checkpoint_interval=1", "iterations=2")
    _run(cfg, 1, tmp_path / "s", stop_after=1)
    manager = CheckpointManager(tmp_path / "s" / "checkpoints")
    state = CheckpointManager.load(manager.latest())
    del state["collection"]
    manager.save(state, 1)
    with pytest.raises(RunError, match="no collection state"):
        StageTrainer(cfg, 1, tmp_path / "s", resume=True)


def test_termination_threshold_schedule(tmp_path):
    cfg = tiny_config("iterations=3", "curriculum.termination_start=0.6", "curriculum.termination_iterations=2",
                      "env.termination_error_threshold=0.3")
    trainer = StageTrainer(cfg, 1, tmp_path / "stage1")
    try:
        assert [trainer.termination_threshold(k) for k in range(4)] == pytest.approx([0.6, 0.45, 0.3, 0.3])
        metrics = trainer.train(stop_after=2)
        assert metrics["curriculum/termination_threshold"] == pytest.approx(0.45)
        assert trainer.base_env.termination_error_threshold == pytest.approx(0.45)
    finally:
        trainer.close()


def test_failure_curriculum_sets_the_env_start_weights_and_resumes_exactly(tmp_path):
    # a tight threshold: the untrained policy loses track (terminates) within the batch
    over = ("curriculum.enabled=true", "curriculum.uniform_mix=0.5", "env.termination_error_threshold=0.05",
            "run.checkpoint_interval=1", "iterations=3")
    straight = StageTrainer(tiny_config(*over), 1, tmp_path / "a")
    try:
        straight.train()
        weights = straight.base_env.start_weights
        assert torch.allclose(weights.double(), straight.curriculum.weights().to(weights.device))
        assert float(straight.curriculum.falls.sum()) > 0
        assert float(weights.max()) > 1.5 * float(weights.min())  # no longer uniform
        a = _params(straight)
    finally:
        straight.close()
    _run(tiny_config(*over), 1, tmp_path / "b", stop_after=1)
    resumed = _run(tiny_config(*over), 1, tmp_path / "b", resume=True)
    b = _params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    assert torch.equal(resumed.curriculum.falls, straight.curriculum.falls)
