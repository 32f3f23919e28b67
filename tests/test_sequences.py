"""Sequences never cross episodes, are padded with frame 0, and target the last frame."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import (
    SequenceSampler,
    frames_view,
    gather_sequences,
    sequence_indices,
)
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers.latents import encode_frames_once

LENGTHS = [5, 2, 7, 1]


def layout(lengths=LENGTHS):
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    return episode, step


def frame_buffer(lengths=LENGTHS, with_pixels=False, storage=None) -> TensorDictReplayBuffer:
    episode, step = layout(lengths)
    n = episode.numel()
    row = torch.arange(n, dtype=torch.float32)
    data = {
        "episode": episode,
        "step": step,
        "speed": row[:, None],
        "action": torch.stack([row, -row, row / 10], -1),
        # latent / codes tagged with the row they come from
        "latent": row.view(n, 1, 1, 1).expand(n, 2, 3, 3).clone(),
        "codes": torch.arange(n).view(n, 1, 1).expand(n, 3, 3).clone(),
    }
    if with_pixels:
        data["pixels"] = torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8)
    rb = TensorDictReplayBuffer(storage=storage or LazyTensorStorage(100))
    rb.extend(TensorDict(data, [n]))
    return rb


def test_sequence_indices_padding_and_boundaries():
    episode, step = layout()
    table = sequence_indices(episode, step, 4)
    assert table.shape == (15, 4)
    # Episode 0 (rows 0..4): padded with row 0 at its start.
    assert table[0].tolist() == [0, 0, 0, 0]
    assert table[1].tolist() == [0, 0, 0, 1]
    assert table[3].tolist() == [0, 1, 2, 3]
    assert table[4].tolist() == [1, 2, 3, 4]
    # Episode 1 (rows 5, 6) never reaches back into episode 0.
    assert table[6].tolist() == [5, 5, 5, 6]
    assert table[14].tolist() == [14, 14, 14, 14]  # one-frame episode
    # Global invariants: same episode everywhere, last column is the end frame, non-decreasing.
    assert (episode[table] == episode[:, None]).all()
    assert torch.equal(table[:, -1], torch.arange(15))
    assert (table.diff(dim=1) >= 0).all()
    assert torch.equal(sequence_indices(episode, step, 1), torch.arange(15)[:, None])


def test_sequence_indices_rejects_bad_layouts():
    episode, step = layout()
    with pytest.raises(ValueError, match="row 3"):
        sequence_indices(episode, torch.cat([step[:3], step[4:5], step[3:4], step[5:]]), 4)
    with pytest.raises(ValueError, match="row 0"):
        sequence_indices(episode[1:], step[1:], 4)  # buffer starts mid-episode
    bad_ep = episode.clone()
    bad_ep[2] = 9
    with pytest.raises(ValueError, match="row 2 has episode 9"):
        sequence_indices(bad_ep, step, 4)
    with pytest.raises(ValueError, match="n_s"):
        sequence_indices(episode, step, 0)
    with pytest.raises(ValueError, match="integer"):
        sequence_indices(episode.float(), step, 4)


def test_gather_targets_last_frame():
    rb = frame_buffer()
    frames = frames_view(rb)
    table = sequence_indices(frames["episode"], frames["step"], 4)
    end = torch.tensor([6, 0, 11])
    out = gather_sequences(frames, table, end, last_keys=("speed", "action", "episode", "step"))
    assert out.batch_size == (3,)
    assert out["latent"].shape == (3, 4, 2, 3, 3) and out["codes"].shape == (3, 4, 3, 3)
    assert out["latent"][:, :, 0, 0, 0].tolist() == [[5, 5, 5, 6], [0, 0, 0, 0], [8, 9, 10, 11]]
    assert torch.equal(out["codes"][:, :, 0, 0], table[end])
    assert out["speed"].flatten().tolist() == [6.0, 0.0, 11.0]
    assert out["action"][:, 0].tolist() == [6.0, 0.0, 11.0]
    assert out["step"].tolist() == [1, 0, 4]
    with pytest.raises(ValueError, match=r"\[0, 15\)"):
        gather_sequences(frames, table, torch.tensor([15]))
    with pytest.raises(KeyError, match="pixels"):
        gather_sequences(frames, table, end, seq_keys=("pixels",))


def test_sampler_respects_allowed_end_frames_and_weights():
    rb = frame_buffer()
    allowed = torch.tensor([3, 4, 9, 12])
    s = SequenceSampler(rb, 4, end_indices=allowed, generator=0,
                        last_keys=("action", "episode"))
    batch = s.sample(64)
    ends = batch["action"][:, 0].long()
    assert set(ends.tolist()) <= set(allowed.tolist())
    # latent's last frame is the target's frame; every frame is in the target's episode.
    assert torch.equal(batch["latent"][:, -1, 0, 0, 0].long(), ends)
    ep = layout()[0]
    assert (ep[batch["codes"][:, :, 0, 0]] == batch["episode"][:, None]).all()
    w = SequenceSampler(rb, 4, end_indices=allowed, weights=torch.tensor([0.0, 0.0, 1.0, 0.0]),
                        last_keys=("action",), generator=1)
    assert set(w.sample(16)["action"][:, 0].tolist()) == {9.0}
    epoch = list(s.iter_epoch(3))
    assert sorted(torch.cat([b["action"][:, 0] for b in epoch]).long().tolist()) == [3, 4, 9, 12]
    assert [b.batch_size[0] for b in s.iter_epoch(3, drop_last=True)] == [3]
    with pytest.raises(ValueError, match="weights"):
        SequenceSampler(rb, 4, end_indices=allowed, weights=torch.ones(3))
    with pytest.raises(ValueError, match="end_indices"):
        SequenceSampler(rb, 4, end_indices=torch.tensor([99]))


def test_sampler_is_reproducible():
    rb = frame_buffer()
    a = SequenceSampler(rb, 4, generator=5).sample(8)
    b = SequenceSampler(rb, 4, generator=5).sample(8)
    assert torch.equal(a["latent"], b["latent"])


@pytest.mark.parametrize("memmap", [False, True])
def test_encode_frames_once_matches_reencoding(tmp_path, memmap):
    torch.manual_seed(0)
    vq = VQVAE(hidden_channels=8, num_res_blocks=1).eval()
    storage = LazyMemmapStorage(100, scratch_dir=tmp_path / "raw") if memmap else None
    raw = frame_buffer(with_pixels=True, storage=storage)
    cached = encode_frames_once(raw, vq, path=str(tmp_path / "enc") if memmap else None,
                                batch_size=4)
    assert len(cached) == len(raw)
    assert isinstance(cached.storage, LazyMemmapStorage if memmap else LazyTensorStorage)
    frames = frames_view(cached)
    assert "pixels" not in frames.keys()
    px = frames_view(raw)["pixels"]
    torch.testing.assert_close(frames["latent"], vq.encode(px).detach())
    assert torch.equal(frames["codes"], vq.codes(px))
    # Cached and re-encoded sequences agree.
    s_cached = SequenceSampler(cached, 4, generator=0)
    s_raw = SequenceSampler(raw, 4, seq_keys=("pixels",), generator=0)
    a, b = s_cached.sample(6), s_raw.sample(6)
    torch.testing.assert_close(a["latent"], vq.encode(b["pixels"]).detach())
    torch.testing.assert_close(a["action"], b["action"])
