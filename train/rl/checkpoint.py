"""The trainer's checkpoints: the one implementation of their format, for ``train`` and ``cf-export``.

A checkpoint is a dict of plain tensors and containers, so it is loaded with
``weights_only=True``. ``best.pt`` / ``last.pt`` of an agent:
``{"format", "actor": Actor.state_dict(), "critic": Critic.state_dict(), "actor_body",
"critic_bodies", "config", "episode", "eval", "metrics"}`` ("actor" / "critic" only where the
networks have the shipped shape); ``state.pt``: everything to resume a population. Bad input
raises ``CheckpointError`` with a one-line message naming the file, which the command-line
tools print as their error. torch is imported inside the functions so that importing this
module (``cf-export --help``) stays cheap.

Memory: a checkpoint is a zip archive that ``torch.save`` writes uncompressed, so what
loading it allocates is bounded by the file's own size. :func:`check_archive` reads the
zip directory before ``torch.load`` and refuses a compressed entry (a 1 MB deflate member
can unpack to gigabytes) and entries whose declared sizes add up to more than the file
holds, so a zip bomb is refused before one byte of it is unpacked.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from runtime.common.atomic import atomic_path

CHECKPOINT_FORMAT = 2


class CheckpointError(Exception):
    """A checkpoint file that is missing, unreadable or does not hold what was asked for."""


def save_atomic(obj: object, path: str | Path) -> Path:
    """torch.save through runtime.common.atomic: a crash at any point leaves either the old file or
    the new one, never a torn one."""
    import torch

    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        torch.save(obj, fh)
    return path


ZIP_OVERHEAD_BYTES = 1 << 20
"""Slack between the sum of the entries' sizes and the file's size: zip headers and torch's
64-byte alignment padding (a few hundred bytes per tensor)."""


def check_archive(path: Path) -> None:
    """CheckpointError unless ``path`` is a zip archive of stored (uncompressed) entries whose
    sizes fit in the file: what ``torch.save`` writes, and nothing that unpacks to more."""
    size = path.stat().st_size
    try:
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a torch checkpoint (torch.save writes a zip archive): {exc}") from None
    packed = [e.filename for e in entries if e.compress_type != zipfile.ZIP_STORED]
    if packed:
        raise CheckpointError(f"{path}: compressed entry {packed[0]!r} (and {len(packed) - 1} more); torch.save "
                              f"stores its entries uncompressed, and a compressed one could unpack to any size")
    declared = sum(e.file_size for e in entries)
    if declared > size + ZIP_OVERHEAD_BYTES:
        raise CheckpointError(f"{path}: its entries declare {declared:,} bytes, the file holds {size:,}; refused "
                              f"before loading")


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint's dict (``weights_only=True``: plain tensors and containers only), after
    :func:`check_archive`."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    check_archive(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise CheckpointError(f"{path}: not a torch checkpoint loadable with weights_only=True: {first}") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: checkpoint holds a {type(ckpt).__name__}, expected a dict")
    return ckpt


def load_actor(path: str | Path, ckpt: dict | None = None):
    """The ``train.rl.networks.Actor`` (eval mode) of a checkpoint ``{"actor": state_dict, ...}``
    or of a bare actor state_dict; the hidden width is read from the weights. ``ckpt``: the
    file's dict when the caller has loaded it already (``load_checkpoint``), so it is read once."""
    from train.rl.networks import Actor

    path = Path(path)
    ckpt = load_checkpoint(path) if ckpt is None else ckpt
    state = ckpt.get("actor", ckpt)
    if not isinstance(state, dict) or "body.0.weight" not in state:
        raise CheckpointError(f"{path}: no actor state_dict (expected key 'actor' holding train.rl.networks.Actor "
                              "weights; an actor of another shape, e.g. action 'delta', is not exportable)")
    import torch

    not_tensors = [str(k) for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if not_tensors or state["body.0.weight"].ndim != 2:
        raise CheckpointError(f"{path}: actor weights {', '.join(not_tensors[:3]) or 'body.0.weight'} are not "
                              "train.rl.networks.Actor tensors (a list, a number or a tensor of another shape)")
    actor = Actor(hidden=int(state["body.0.weight"].shape[0]))
    try:
        actor.load_state_dict(state)  # obs_offset / obs_scale are buffers: they come with the weights
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or ["mismatch"])[0]
        raise CheckpointError(f"{path}: actor weights do not fit train.rl.networks.Actor: {first}") from None
    return actor.eval()


def actor_controller(actor):
    """A ``runtime.contracts`` controller that drives with a torch ``Actor`` (float32 inputs,
    no gradients): how a checkpoint is rolled out without exporting it."""
    import numpy as np
    import torch

    from runtime.contracts import ControllerBase

    class ActorController(ControllerBase):
        label = "torch-actor"

        def act(self, obs):
            with torch.no_grad():
                x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
                return actor(x)[:, 0].double().numpy()

    return ActorController()
