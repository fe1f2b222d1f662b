"""FailureCurriculum: falls -> start weights (hand-computed values), decay, state, bad input."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_mmppo.training.curriculum import FailureCurriculum


def _batch(terminated, clip, frame, shape=None):
    n = len(clip)
    td = TensorDict({"next": {"terminated": torch.tensor(terminated).reshape(n, 1),
                              "done": torch.ones(n, 1, dtype=torch.bool),
                              "clip_index": torch.tensor(clip), "frame_index": torch.tensor(frame)}},
                    batch_size=[n])
    return td if shape is None else td.reshape(*shape)


def test_starts_uniform_and_sums_to_one():
    cur = FailureCurriculum([10, 0, 25], bin_frames=10)
    w = cur.weights()
    assert w.shape == (35,) and w.dtype == torch.float64
    assert torch.allclose(w, torch.full((35,), 1 / 35, dtype=torch.float64))
    assert cur.num_bins == 1 + 0 + 3


def test_fall_is_counted_lead_frames_before_in_its_clip():
    cur = FailureCurriculum([10, 0, 25], bin_frames=10, lead_frames=5, uniform_mix=0.2, decay=1.0)
    # clip 2 falls at frame 27 -> start 22 -> clip 2's third bin (starts 20..24, 5 starts)
    cur.update(_batch([True], [2], [27]))
    w = cur.weights()
    expect = torch.full((35,), 0.2 / 35, dtype=torch.float64)
    expect[10 + 20:] += 0.8 / 5
    assert torch.allclose(w, expect)
    assert float(w.sum()) == pytest.approx(1.0)


def test_lead_moves_a_fall_into_an_earlier_bin():
    """Falls whose own frame and ``frame - lead_frames`` lie in different bins count for the earlier bin."""
    cur = FailureCurriculum([40, 30], bin_frames=10, lead_frames=5, uniform_mix=0.25, decay=1.0)
    # clip 0 frame 12 -> start 7: bin 0 (frame 12 itself is in bin 1); clip 0 frame 7 -> start 2: bin 0;
    # clip 1 frame 21 -> start 16: clip 1's bin 1, global bin 4 + 1 (frame 21 itself is in clip 1's bin 2)
    cur.update(_batch([True, True, True], [0, 0, 1], [12, 7, 21]))
    assert cur.falls.tolist() == [2, 0, 0, 0, 0, 1, 0]
    w = cur.weights()
    expect = torch.full((70,), 0.25 / 70, dtype=torch.float64)
    expect[0:10] += 0.75 * (2 / 3) / 10  # clip 0's starts 0..9
    expect[40 + 10:40 + 20] += 0.75 * (1 / 3) / 10  # clip 1's starts 10..19
    assert torch.allclose(w, expect, rtol=0, atol=1e-15)
    assert float(w.sum()) == pytest.approx(1.0)


def test_lead_is_clamped_to_the_clip_and_truncations_do_not_count():
    cur = FailureCurriculum([40, 20], bin_frames=10, lead_frames=15, uniform_mix=0.5, decay=1.0)
    # frame 3 - 15 < 0 -> bin 0 of clip 0; clip 1 frame 60 -> start 45 > last start 19 -> clip 1's last bin
    cur.update(_batch([True, True, False], [0, 1, 1], [3, 60, 5]))
    assert cur.falls.tolist() == [1, 0, 0, 0, 0, 1]


def test_any_batch_shape_and_decay():
    cur = FailureCurriculum([30], bin_frames=10, lead_frames=0, decay=0.5)
    cur.update(_batch([True, False, True, True], [0, 0, 0, 0], [1, 2, 15, 29], shape=(2, 2)))
    assert cur.falls.tolist() == [1, 1, 1]
    cur.update(_batch([False], [0], [0]))
    assert cur.falls.tolist() == [0.5, 0.5, 0.5]


def test_uniform_mix_one_is_no_curriculum():
    cur = FailureCurriculum([30, 30], bin_frames=10, uniform_mix=1.0)
    cur.update(_batch([True], [1], [25]))
    assert torch.allclose(cur.weights(), torch.full((60,), 1 / 60, dtype=torch.float64))


def test_state_round_trip_and_mismatch():
    cur = FailureCurriculum([30, 30], bin_frames=10, lead_frames=0)
    cur.update(_batch([True], [1], [25]))
    other = FailureCurriculum([30, 30], bin_frames=10, lead_frames=0)
    other.load_state_dict(cur.state_dict())
    assert torch.equal(other.weights(), cur.weights())
    with pytest.raises(ValueError, match="other clips or another bin_frames"):
        FailureCurriculum([30], bin_frames=10).load_state_dict(cur.state_dict())


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_start_frames=[]), "at least one start"),
    (dict(num_start_frames=[0, 0]), "at least one start"),
    (dict(num_start_frames=[5, -1]), "non-negative"),
    (dict(num_start_frames=[5], bin_frames=0), "bin_frames must be >= 1"),
    (dict(num_start_frames=[5], uniform_mix=0.0), r"uniform_mix must be in \(0, 1\]"),
    (dict(num_start_frames=[5], decay=1.5), r"decay must be in \(0, 1\]"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FailureCurriculum(**kwargs)


def test_missing_key_and_bad_clip_index():
    cur = FailureCurriculum([30], bin_frames=10)
    with pytest.raises(KeyError, match="frame_index"):
        cur.update(_batch([True], [0], [1]).exclude(("next", "frame_index")))
    with pytest.raises(ValueError, match="clip_index out of range"):
        cur.update(_batch([True], [3], [1]))
