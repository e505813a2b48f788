"""``model.pt``'s recorded ``config`` and ``meta``, read without importing torch.

``gdm-experiment`` checks every cached training's ``model.pt`` against what its task would train
now (``train.experiment.model_differences``), also when it only re-renders a finished run, where
importing torch would be most of the time (about 1.3 s of 2 s).  A ``model.pt`` is a zip archive
(``torch.save``'s format) whose ``*/data.pkl`` pickles a dict; its ``config`` and ``meta`` are plain
data, and only ``state_dict`` refers to torch, by three names.  This reads that pickle allowing just
those names, with the tensors left as placeholders (their bytes are never read).  Anything else in
it, or any other layout, is :class:`NotPlain`, and the caller falls back to
``train.checkpoint.load_checkpoint`` (torch), which stays the one authority on what a model file
holds; a test holds the two equal on a trained model.
"""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path
from typing import Any

from gdm_edge.meta import validate_meta


class NotPlain(Exception):
    """The file is not a model.pt this reader can read without torch (the caller uses torch)."""


class _Tensor:
    """What a tensor of the state_dict unpickles to here: nothing of it is read."""

    def __init__(self, *args: Any) -> None:
        pass


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _Tensor,
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name.endswith("Storage"):  # the storage type in a tensor's reference
            return _Tensor
        raise NotPlain(f"{module}.{name}")

    def persistent_load(self, pid: Any) -> Any:  # a tensor's storage: left in the archive
        return None


def read_model_config(path: str | Path) -> tuple[dict, dict]:
    """``(config, meta)`` of a gdm-edge ``model.pt``, with no torch import; NotPlain if it is not one
    this reader can read (then ``load_checkpoint`` gives the answer, or the error)."""
    try:
        with zipfile.ZipFile(path) as z:
            (name,) = [n for n in z.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            ckpt = _Unpickler(z.open(name)).load()
        if not isinstance(ckpt, dict) or not {"state_dict", "config", "meta"} <= set(ckpt):
            raise NotPlain("not a gdm-edge checkpoint")
        validate_meta(ckpt["meta"])
    except NotPlain:
        raise
    except Exception as e:  # any other layout, a torn file, a meta of another format: torch decides
        raise NotPlain(f"{type(e).__name__}: {e}") from e
    if not isinstance(ckpt["config"], dict):
        raise NotPlain("config is not a table")
    return ckpt["config"], ckpt["meta"]
