"""The pretrained-weights file: written atomically, with its config, data source and a hash.

One ``torch.save`` file (``encoder.pt``, written with
:func:`~torchrl_sfl.agents.checkpoint.atomic_save`) holds the siamese network's state dict
and a record: the network sizes, the pretraining config, the data source (maze seeds,
episodes, steps, frame format), the measured figures and ``weights_sha256``, a SHA-256 over
every tensor of the state dict (names, dtypes, shapes and bytes, in name order). A JSON copy
of the record (no tensors) lies beside it (``encoder.json``) for people and for cheap
look-ups such as the frame format.

Loading recomputes the hash and refuses a file whose weights do not match it (corrupted or
edited), a file that does not unpickle (truncated), and one of another format version, each
with a ``ValueError`` that says how to remake it.

Example:
    >>> import tempfile, pathlib
    >>> from torchrl_sfl.pretraining.siamese import SiameseReachability
    >>> net = SiameseReachability(embedding_dim=8, head_hidden=(16,), device="cpu")
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "encoder.pt"
    >>> digest = save_pretrained(path, net, config={}, data={}, metrics={})
    >>> load_pretrained(path).record["weights_sha256"] == digest
    True
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch

from torchrl_sfl.agents.checkpoint import atomic_save, atomic_write_text

__all__ = [
    "WEIGHTS_FORMAT",
    "WEIGHTS_FORMAT_VERSION",
    "PRETRAIN_COMMAND",
    "PretrainedWeights",
    "weights_sha256",
    "save_pretrained",
    "load_pretrained",
    "read_record",
    "SHIPPED_WEIGHTS",
    "SHIPPED_COMMAND",
    "SHIPPED_SHA256",
    "shipped_weights",
    "SHIPPED_LABEL",
    "weights_label",
    "resolve_weights",
]

#: The ``format`` entry of a weights file.
WEIGHTS_FORMAT = "torchrl_sfl.pretrained_encoder"
#: Bump when a saved key changes meaning or goes.
WEIGHTS_FORMAT_VERSION = 1
#: How to make a weights file (quoted in error messages).
PRETRAIN_COMMAND = "python -m torchrl_sfl.pretraining --preset cpu --out DIR"

#: The CPU-size weights that ship in the package (1.2 MB): the ViZDoom CPU presets' default
#: encoder, so that ``examples/sfl_vizdoom.py`` needs no pretraining on first run. Made by
#: :data:`SHIPPED_COMMAND` (64 generated mazes, never an evaluation map; docs/pretraining.md),
#: the file ``DIR/encoder.pt`` copied here with its JSON record beside it.
SHIPPED_WEIGHTS = Path(__file__).with_name("assets") / "vizdoom_cpu_infonce.pt"
#: The command that made :data:`SHIPPED_WEIGHTS` (10K steps of the InfoNCE objective).
SHIPPED_COMMAND = ("python -m torchrl_sfl.pretraining --preset cpu --steps 10000 --objective infonce --lr 0.0003 "
                   "--threads 1 --out DIR")
#: The weights hash of :data:`SHIPPED_WEIGHTS` (``weights_sha256`` of its record): a file that
#: does not match it is not the one the docs measured.
SHIPPED_SHA256 = "9e8b45c76bbe9e2fe1bd541a89e560d9776a5346067cde6558c36340984efa82"


#: How a run records the shipped weights (its ``--encoder-weights``): by hash, not by the
#: installation's path, so that a run resumes after the package moves or is reinstalled.
SHIPPED_LABEL = "shipped:" + SHIPPED_SHA256[:12]


def weights_label(path: str | os.PathLike) -> str:
    """What a run records for its weights file: :data:`SHIPPED_LABEL` for the shipped file,
    else the path.

    Example:
        >>> weights_label(SHIPPED_WEIGHTS) == SHIPPED_LABEL, weights_label("runs/p/encoder.pt")
        (True, 'runs/p/encoder.pt')
    """
    path = Path(path)
    if path.is_file() and SHIPPED_WEIGHTS.is_file() and path.resolve() == SHIPPED_WEIGHTS.resolve():
        return SHIPPED_LABEL
    return str(path)


def resolve_weights(label: str | os.PathLike) -> Path:
    """The weights file a run's recorded ``--encoder-weights`` names (:func:`weights_label`).

    Raises:
        ValueError: the run used shipped weights of another hash than this installation ships.
        FileNotFoundError: the shipped weights are missing from this installation.
    """
    text = str(label)
    if text == SHIPPED_LABEL:
        return shipped_weights()
    if text.startswith("shipped:"):
        raise ValueError(f"the run used the weights shipped with another torchrl-sfl ({text}); this installation "
                         f"ships {SHIPPED_LABEL}: install that version, or pass its weights file")
    return Path(text)


def shipped_weights() -> Path:
    """The path of the weights shipped in the package (:data:`SHIPPED_WEIGHTS`).

    Raises:
        FileNotFoundError: the package was installed without them (a source tree that lacks
            ``torchrl_sfl/pretraining/assets``), with the command that makes them.

    Example:
        >>> shipped_weights().name
        'vizdoom_cpu_infonce.pt'
    """
    if not SHIPPED_WEIGHTS.is_file():
        raise FileNotFoundError(f"the shipped encoder weights {str(SHIPPED_WEIGHTS)!r} are missing from this "
                                f"installation; make a file with {SHIPPED_COMMAND} and pass DIR/encoder.pt")
    return SHIPPED_WEIGHTS


def weights_sha256(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of a state dict: every entry's name, dtype, shape and bytes, by name.

    Example:
        >>> a = weights_sha256({"w": torch.ones(2)})
        >>> a == weights_sha256({"w": torch.ones(2)}), a == weights_sha256({"w": torch.zeros(2)})
        (True, False)
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().to("cpu").contiguous()
        h.update(name.encode())
        h.update(f"|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class PretrainedWeights(NamedTuple):
    """A loaded weights file: the siamese ``net`` (eval mode) and its ``record``."""

    net: Any
    record: dict


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def save_pretrained(path: str | os.PathLike, net, *, config: dict, data: dict, metrics: dict) -> str:
    """Write ``net``'s weights and record to ``path`` (and ``path.json``), atomically.

    Returns:
        The weights' SHA-256 (hex), also stored in the record.
    """
    path = Path(path)
    state = {k: v.detach().to("cpu").clone() for k, v in net.state_dict().items()}
    digest = weights_sha256(state)
    record = {
        "format": WEIGHTS_FORMAT,
        "format_version": WEIGHTS_FORMAT_VERSION,
        "net_kwargs": dict(net.net_kwargs),
        "config": config,
        "data": data,
        "metrics": metrics,
        "weights_sha256": digest,
        "torch_version": str(torch.__version__),
    }
    atomic_save({**record, "state_dict": state}, path)
    atomic_write_text(json.dumps(record, indent=2, default=str) + "\n", _sidecar(path))
    return digest


def _read(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(
            f"pretrained weights {str(path)!r} do not exist; make them with {PRETRAIN_COMMAND} "
            "(the file is DIR/encoder.pt)"
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, flipped bytes, not a torch file
        raise ValueError(
            f"pretrained weights {str(path)!r} cannot be read ({type(e).__name__}: {e}); the file is "
            f"truncated or corrupt: remake it with {PRETRAIN_COMMAND}"
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != WEIGHTS_FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a torchrl-sfl pretrained-encoder file (no format "
            f"{WEIGHTS_FORMAT!r}); make one with {PRETRAIN_COMMAND}"
        )
    if obj.get("format_version") != WEIGHTS_FORMAT_VERSION:
        raise ValueError(
            f"{str(path)!r} has weights format version {obj.get('format_version')!r}; this torchrl-sfl "
            f"reads version {WEIGHTS_FORMAT_VERSION}: remake it with {PRETRAIN_COMMAND}"
        )
    return obj


def read_record(path: str | os.PathLike) -> dict:
    """The record of a weights file (network sizes, config, data, metrics, hash), without
    building the network; the JSON copy beside it is not trusted (the ``.pt`` is read)."""
    obj = _read(Path(path))
    return {k: v for k, v in obj.items() if k != "state_dict"}


def load_pretrained(
    path: str | os.PathLike, *, device: str | torch.device | None = "cpu", expected_sha256: str | None = None
) -> PretrainedWeights:
    """Load a weights file into a :class:`~torchrl_sfl.pretraining.siamese.SiameseReachability`
    (eval mode, on ``device``), after checking the weights' hash.

    Args:
        path: the ``encoder.pt`` written by :func:`save_pretrained`.
        device: where the network goes (``None``/``"auto"``: CUDA when present).
        expected_sha256: if given, the hash the weights must have (e.g. a published one).

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable, another format or version, or the weights do not match their
            hash (or ``expected_sha256``).
    """
    from torchrl_sfl.pretraining.siamese import SiameseReachability, resolve_device

    path = Path(path)
    obj = _read(path)
    state = obj["state_dict"]
    digest = weights_sha256(state)
    if digest != obj.get("weights_sha256"):
        raise ValueError(
            f"pretrained weights {str(path)!r} do not match their hash: the file records "
            f"{obj.get('weights_sha256')}, its weights hash to {digest}. The file is corrupt or was "
            f"modified; remake it with {PRETRAIN_COMMAND}"
        )
    if expected_sha256 is not None and digest != expected_sha256:
        raise ValueError(f"pretrained weights {str(path)!r} hash to {digest}, not the expected {expected_sha256}")
    kw = obj["net_kwargs"]
    net = SiameseReachability(**kw, device="cpu")
    net.load_state_dict(state)
    net.to(resolve_device(device)).eval()
    return PretrainedWeights(net, {k: v for k, v in obj.items() if k != "state_dict"})
