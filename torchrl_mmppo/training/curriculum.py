"""A start-state curriculum weighted by recent failure: where the policy falls, start there more often.

Reference state initialisation draws an episode's start (clip, frame) uniformly over the clips'
valid starts. A policy that has learned the first second of every clip but falls at the same
turn of one walk then spends most of its frames on what it already does. :class:`FailureCurriculum`
keeps a decaying count of falls (terminations, not truncations at the clip's end) per
(clip, bin of ``bin_frames`` start frames), attributed to the bin ``lead_frames`` before the fall,
and turns it into start weights: ``uniform_mix`` of the probability stays uniform over all valid
starts (every part of every clip keeps being practised), the rest is shared in proportion to the
fall counts. The weights are a flat tensor over the valid starts in the env's order (clip 0's
starts ``0 .. num_start_frames[0] - 1``, then clip 1's, ...), the layout of
``HumanoidMimicEnv.start_weights``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["FailureCurriculum"]


class FailureCurriculum:
    """Start weights over (clip, start frame) from the recent falls of the policy.

    Args:
        num_start_frames: valid start frames per clip (``HumanoidMimicEnv.num_start_frames``).
        bin_frames: start frames per bin (30 = 0.9 s at the clips' 0.03 s step).
        lead_frames: a fall at frame ``f`` counts for the bin of start frame ``f - lead_frames``
            (clamped to the clip's valid starts): episodes start a little before the fall.
        uniform_mix: share of the start probability kept uniform over all valid starts, in ``(0, 1]``
            (1 = no curriculum).
        decay: factor applied to the fall counts at every :meth:`update` (``1`` = never forget).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cur = FailureCurriculum([60, 30], bin_frames=30, lead_frames=0, uniform_mix=0.5)
        >>> cur.weights().sum().item(), cur.weights().shape
        (1.0, torch.Size([90]))
        >>> batch = TensorDict({"next": {"terminated": torch.tensor([[True], [False]]),
        ...                              "done": torch.tensor([[True], [False]]),
        ...                              "clip_index": torch.tensor([0, 1]),
        ...                              "frame_index": torch.tensor([45, 3])}}, batch_size=[2])
        >>> cur.update(batch)
        >>> w = cur.weights()  # half uniform (1/180 per start), half on clip 0's second bin (1/60 per start)
        >>> round(w[0].item() * 180, 3), round(w[30].item() * 180, 3), round(w[60].item() * 180, 3)
        (1.0, 4.0, 1.0)
    """

    def __init__(self, num_start_frames: Sequence[int], *, bin_frames: int = 30, lead_frames: int = 15,
                 uniform_mix: float = 0.5, decay: float = 0.95):
        starts = torch.as_tensor(list(num_start_frames), dtype=torch.int64)
        if starts.ndim != 1 or len(starts) == 0 or bool((starts < 0).any()) or int(starts.sum()) == 0:
            raise ValueError(f"num_start_frames must be non-negative counts per clip with at least one start, "
                             f"got {list(num_start_frames)}")
        if int(bin_frames) < 1 or int(lead_frames) < 0:
            raise ValueError(f"bin_frames must be >= 1 and lead_frames >= 0, got {bin_frames}, {lead_frames}")
        if not 0.0 < float(uniform_mix) <= 1.0:
            raise ValueError(f"uniform_mix must be in (0, 1], got {uniform_mix}")
        if not 0.0 < float(decay) <= 1.0:
            raise ValueError(f"decay must be in (0, 1], got {decay}")
        self.num_start_frames = starts
        self.bin_frames, self.lead_frames = int(bin_frames), int(lead_frames)
        self.uniform_mix, self.decay = float(uniform_mix), float(decay)
        self._bins_per_clip = (starts + self.bin_frames - 1) // self.bin_frames
        self._first_bin = torch.cumsum(self._bins_per_clip, 0) - self._bins_per_clip
        # bin of every valid start, in the env's flat order
        clip_of_start = torch.repeat_interleave(torch.arange(len(starts)), starts)
        frame_of_start = torch.arange(int(starts.sum())) - torch.repeat_interleave(torch.cumsum(starts, 0) - starts, starts)
        self._start_bin = self._first_bin[clip_of_start] + frame_of_start // self.bin_frames
        self._bin_size = torch.bincount(self._start_bin, minlength=int(self._bins_per_clip.sum())).double()
        self.falls = torch.zeros(int(self._bins_per_clip.sum()), dtype=torch.float64)

    @property
    def num_bins(self) -> int:
        return len(self.falls)

    def update(self, batch: TensorDictBase) -> None:
        """Decay the counts, then count the falls of a collected batch (any batch shape).

        Reads ``("next", "terminated")``, ``("next", "clip_index")`` and ``("next", "frame_index")``.
        """
        for key in (("next", "terminated"), ("next", "clip_index"), ("next", "frame_index")):
            if key not in batch.keys(True):
                raise KeyError(f"FailureCurriculum.update needs {key!r} in the batch (the env writes it)")
        fell = batch.get(("next", "terminated")).reshape(-1).bool()
        clip = batch.get(("next", "clip_index")).reshape(-1)[fell].long().cpu()
        frame = batch.get(("next", "frame_index")).reshape(-1)[fell].long().cpu()
        if len(clip) and (int(clip.min()) < 0 or int(clip.max()) >= len(self.num_start_frames)):
            raise ValueError(f"clip_index out of range for {len(self.num_start_frames)} clips: {clip.unique().tolist()}")
        self.falls *= self.decay
        if not len(clip):
            return
        start = (frame - self.lead_frames).clamp_min(0)
        start = torch.minimum(start, (self.num_start_frames[clip] - 1).clamp_min(0))
        bins = self._first_bin[clip] + start // self.bin_frames
        valid = self.num_start_frames[clip] > 0
        self.falls += torch.bincount(bins[valid], minlength=self.num_bins).double()

    def weights(self) -> torch.Tensor:
        """Start probabilities, ``[sum(num_start_frames)]`` float64 summing to 1."""
        n = float(self.num_start_frames.sum())
        uniform = torch.full((int(n),), 1.0 / n, dtype=torch.float64)
        total = float(self.falls.sum())
        if total <= 0.0:
            return uniform
        per_start = (self.falls / total / self._bin_size.clamp_min(1))[self._start_bin]
        return self.uniform_mix * uniform + (1.0 - self.uniform_mix) * per_start

    def state_dict(self) -> dict:
        return {"falls": self.falls.clone()}

    def load_state_dict(self, state: dict) -> None:
        falls = torch.as_tensor(state["falls"], dtype=torch.float64)
        if falls.shape != self.falls.shape:
            raise ValueError(f"curriculum state has {tuple(falls.shape)} bins, this curriculum {tuple(self.falls.shape)}: "
                             "it was made for other clips or another bin_frames")
        self.falls = falls.clone()
