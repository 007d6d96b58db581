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


def test_row_copy_storage_other_layouts_and_checkpoints_match_lazy_storage():
    # nested tensordicts with extra batch dims and non-tensor leaves are read as LazyTensorStorage
    # reads them; a checkpoint of either storage loads into the other, wrapped around, and writing
    # goes on at the same place
    def data(i, n):
        td = TensorDict({"x": torch.arange(n) + 100 * i,
                         "grid": TensorDict({"y": torch.arange(n * 3).reshape(n, 3)}, [n, 3])}, [n])
        return td

    ref, fast = LazyTensorStorage(50), RowCopyTensorStorage(50)
    rbs = [TensorDictReplayBuffer(storage=s) for s in (ref, fast)]
    for i in range(4):  # 4 x 17 rows into 50
        for rb in rbs:
            rb.extend(data(i, 17))
    index = torch.tensor([49, 0, 16, 33])
    a, b = ref.get(index), fast.get(index)
    assert a["grid"].batch_size == b["grid"].batch_size == (4, 3) and (a == b).all()
    for src, dst_cls in ((rbs[1], LazyTensorStorage), (rbs[0], RowCopyTensorStorage), (rbs[1], RowCopyTensorStorage)):
        loaded = TensorDictReplayBuffer(storage=dst_cls(50))
        loaded.load_state_dict(src.state_dict())
        assert len(loaded) == 50 and (loaded.storage.get(torch.arange(50)) == ref.get(torch.arange(50))).all()
        loaded.extend(data(9, 7))
        twin = TensorDictReplayBuffer(storage=LazyTensorStorage(50))
        twin.load_state_dict(rbs[0].state_dict())
        twin.extend(data(9, 7))
        assert (loaded.storage.get(torch.arange(50)) == twin.storage.get(torch.arange(50))).all()
    plain = RowCopyTensorStorage(8)
    rb = TensorDictReplayBuffer(storage=plain)
    td = TensorDict({"x": torch.arange(5)}, [5])
    td.set_non_tensor("tag", "a")
    rb.extend(td)
    lazy = TensorDictReplayBuffer(storage=LazyTensorStorage(8))
    lazy.extend(td)
    got, want = plain.get(torch.tensor([4, 0])), lazy.storage.get(torch.tensor([4, 0]))
    assert torch.equal(got["x"], want["x"])
    assert list(got.get_non_tensor("tag")) == list(want.get_non_tensor("tag")) == ["a", "a"]
