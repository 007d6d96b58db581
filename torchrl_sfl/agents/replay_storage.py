"""A replay storage that moves rows as blocks: :class:`RowCopyTensorStorage`."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import LazyTensorStorage

__all__ = ["RowCopyTensorStorage"]


def _as_run(cursor) -> slice | None:
    """``cursor`` as a slice when it is a 1-D integer tensor of consecutive indices, else ``None``."""
    if not isinstance(cursor, torch.Tensor) or cursor.dim() != 1 or cursor.numel() < 2 or cursor.is_floating_point():
        return None
    first = int(cursor[0])
    if first < 0 or not bool((cursor[1:] - cursor[:-1] == 1).all()):
        return None
    return slice(first, first + cursor.numel())


def _plain(storage: TensorDict) -> bool:
    """Whether every leaf of ``storage`` is a tensor and every nested tensordict has its batch
    size: then ``apply(index_select)`` gives what indexing does (whose nested tensordicts keep
    their own extra batch dims, which ``apply`` would not)."""
    for value in storage.values(True):
        if isinstance(value, TensorDictBase):
            if type(value) is not TensorDict or value.batch_size != storage.batch_size:
                return False
        elif not isinstance(value, torch.Tensor):
            return False
    return True


class RowCopyTensorStorage(LazyTensorStorage):
    """``LazyTensorStorage`` that writes a run of consecutive rows as a slice and reads rows
    with ``index_select``: the same data and bookkeeping, without advanced indexing.

    The round-robin writer extends with a tensor of consecutive storage indices (two runs when
    it wraps around), and ``torch.Tensor.__setitem__`` with an index tensor is an element-wise
    ``index_put_``; a slice is a block copy. Reading a sample's rows with a 1-D index tensor
    goes through ``index_select`` instead of ``__getitem__``. Any other cursor, index or layout (a storage of
    more than one dim, non-tensor leaves, nested tensordicts with extra batch dims, an index on
    another device) is handled by ``LazyTensorStorage``.

    Args: those of ``LazyTensorStorage``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=RowCopyTensorStorage(10))
        >>> _ = rb.extend(TensorDict({"x": torch.arange(12)}, [12]))  # wraps around
        >>> rb.storage.get(torch.tensor([9, 0, 1]))["x"]
        tensor([ 9, 10, 11])
    """

    def set(self, cursor, data, *, set_cursor: bool = True):
        run = _as_run(cursor)
        if (run is None or run.stop > self.max_size or self.ndim != 1
                or not (isinstance(data, torch.Tensor) or is_tensor_collection(data))):
            return super().set(cursor, data, set_cursor=set_cursor)
        if set_cursor:  # the base class's bookkeeping, with the cursor it was given
            self._set_last_cursor(cursor)
            self._get_new_len(data, cursor)
        return super().set(run, data, set_cursor=False)

    def get(self, index):
        storage, given = self._storage, index
        if isinstance(index, tuple) and len(index) == 1:  # (the samplers' form of a 1-D index)
            index = index[0]
        if (not self.initialized or self.ndim != 1 or type(storage) is not TensorDict
                or not isinstance(index, torch.Tensor) or index.dim() != 1 or index.dtype != torch.long
                or index.device != storage.device or not index.numel() or int(index.min()) < 0
                or not _plain(storage)):
            return super().get(given)
        if not self._is_full:
            storage = storage[: self._len_along_dim0]
        if int(index.max()) >= storage.shape[0]:
            return super().get(given)  # (raises as the base class does)
        return storage.apply(lambda x: x.index_select(0, index), batch_size=torch.Size([index.numel()]))
