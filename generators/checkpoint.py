"""TAE checkpoints: weights in safetensors plus JSON metadata; loading never unpickles.

A checkpoint ``FILE`` is two files: ``FILE`` (safetensors weights, with the metadata JSON also embedded in the
safetensors header under ``"tae"``) and nothing else, so it travels as one file. The metadata holds the format
name and version, the model config, the dataset manifest hash, the prior parameters and any metrics.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from generators.atomic_io import atomic_path
from generators.errors import BadInput, user_input
from generators.tae import TAE, TAEConfig

CHECKPOINT_FORMAT = "tae-stress-tae"
CHECKPOINT_VERSION = 1


def save_checkpoint(model: TAE, path: str | os.PathLike, metadata: dict | None = None) -> Path:
    """Write the model's weights and metadata atomically to ``path`` (a ``.safetensors`` file)."""
    path = Path(path)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": model.cfg.to_dict(),
        **(metadata or {}),
    }
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, tmp, metadata={"tae": json.dumps(meta, sort_keys=True)})
    return path


def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata of a checkpoint; ``ValueError`` names what is wrong with a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"TAE checkpoint {path} does not exist; train one with `tae-stress train-generator`")
    with open(path, "rb") as fh:
        head = fh.read(9)
    # safetensors: an 8-byte little-endian header length, then the JSON header; its first byte may be 0x80 too
    looks_safetensors = len(head) == 9 and head[8:9] == b"{"
    if not looks_safetensors and (head[:1] == b"\x80" or head[:2] == b"PK"):
        raise BadInput(
            f"{path} is a pickle / torch.save file; TAE checkpoints are safetensors and pickles are never loaded "
            "(they can run arbitrary code)"
        )
    try:
        with safe_open(str(path), framework="pt") as fh:
            header = fh.metadata() or {}
    except (SafetensorError, OSError) as exc:
        raise BadInput(f"{path} is not a readable safetensors file ({exc}); it may be truncated") from exc
    if "tae" not in header:
        raise BadInput(f"{path} is a safetensors file but not a TAE checkpoint (no 'tae' metadata)")
    meta = json.loads(header["tae"])
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise BadInput(f"{path} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise BadInput(
            f"{path} is checkpoint version {meta.get('version')!r}; this tae-stress reads {CHECKPOINT_VERSION}"
        )
    return meta


def load_checkpoint(path: str | os.PathLike) -> tuple[TAE, dict]:
    """Build the model a checkpoint describes and load its weights; returns (model in eval mode, metadata)."""
    meta = read_metadata(path)
    with user_input():  # the config stored in the file, e.g. one with unknown keys
        config = TAEConfig.from_dict(meta["config"])
    model = TAE(config)
    try:
        with safe_open(str(path), framework="pt") as fh:
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    except (SafetensorError, OSError) as exc:
        raise BadInput(f"{path}: weights cannot be read ({exc}); the file may be truncated") from exc
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape)
    if missing or unexpected or wrong:
        raise BadInput(
            f"{path} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}, "
            f"wrong shapes {wrong[:5]}"
        )
    model.load_state_dict(tensors)
    model.eval()
    return model, meta
