"""RowCopyTensorStorage holds and returns what LazyTensorStorage does."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from torchrl_sfl.agents import SFLConfig, build_sfl_replay
from torchrl_sfl.agents.replay_storage import RowCopyTensorStorage


def _batch(i: int, n: int, g: torch.Generator) -> TensorDict:
    return TensorDict({
        "pixels": torch.randint(0, 255, (n, 4, 6, 8), dtype=torch.uint8, generator=g),
        "action": torch.randint(0, 7, (n,), generator=g),
        "next": {"pixels": torch.randint(0, 255, (n, 4, 6, 8), dtype=torch.uint8, generator=g),
                 "terminated": torch.rand(n, 1, generator=g) < 0.1},
        "collector": {"traj_ids": torch.arange(n) // 40 + 10 * i},
    }, [n])


def test_row_copy_storage_holds_and_samples_what_lazy_storage_does():
    def replay(cls):
        return TensorDictReplayBuffer(storage=cls(1000), sampler=SliceSampler(
            slice_len=16, traj_key=("collector", "traj_ids"), strict_length=True))

    ref, fast = replay(LazyTensorStorage), replay(RowCopyTensorStorage)
    g = torch.Generator().manual_seed(0)
    for i in range(12):  # 1536 rows into 1000: the writer wraps around
        data = _batch(i, 128 if i != 5 else 1, g)
        assert torch.equal(ref.extend(data), fast.extend(data))
        n = len(ref)
        assert len(fast) == n and fast.storage._last_cursor_index == ref.storage._last_cursor_index
        assert (fast.storage._storage[:n] == ref.storage._storage[:n]).all()
        torch.manual_seed(i)
        a = ref.sample(128)
        torch.manual_seed(i)
        b = fast.sample(128)
        assert a.batch_size == b.batch_size and set(a.keys(True)) == set(b.keys(True)) and (a == b).all()
    for index in (torch.tensor([3, 999, 0]), (torch.tensor([7, 7]),), slice(10, 20), 4, [1, 2]):
        assert (fast.storage.get(index) == ref.storage.get(index)).all()
    loaded = replay(RowCopyTensorStorage)
    loaded.load_state_dict(ref.state_dict())
    assert (loaded.storage.get(torch.arange(1000)) == ref.storage.get(torch.arange(1000))).all()


def test_the_trainer_replay_uses_it():
    assert isinstance(build_sfl_replay(SFLConfig.preset("minigrid-fourroom")).storage, RowCopyTensorStorage)
