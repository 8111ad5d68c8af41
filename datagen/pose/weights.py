"""The torch side of a run's files: the device a command runs on, and loading and saving weights.

Shared by the pose estimators (`datagen train`, `predict`) and the learned marker remover: a device that
is not there is refused by name before any work, and a model or checkpoint file is opened with torch's
weights-only loader and checked key by key, tensor by tensor (shapes, NaNs) before any of it is used.
"""
from __future__ import annotations

import io
from pathlib import Path

import torch
from torch import nn

from ..errors import DatagenError
from ..fileio import write_bytes_atomic


def pick_device(name: str, option: str = "--device") -> torch.device:
    """auto (CUDA when torch sees a GPU, else the CPU), cpu, cuda or cuda:N, checked to exist on this
    machine before any work starts: a missing GPU is a message naming the option, not a traceback
    (or a model file called corrupt) later."""
    name = str(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise DatagenError(f"{option} '{name}': not a device datagen runs torch on; use auto (a GPU when torch "
                           f"sees one), cpu, cuda or cuda:N")
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise DatagenError(f"{option} {name}: torch sees no CUDA GPU on this machine (torch {torch.__version__}, "
                               f"built for CUDA {torch.version.cuda or 'none: a CPU-only build'}); use {option} cpu "
                               f"or auto")
        if dev.index is not None and dev.index >= n:
            raise DatagenError(f"{option} {name}: this machine has {n} CUDA GPU(s), cuda:0..cuda:{n - 1}; choose one "
                               f"of them")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise DatagenError(f"{option} {name}: Apple's MPS is not available on this machine; use {option} cpu or auto")
    return dev


# What `train` writes, key by key: a file that torch loads but that lacks one of these (a list, `{}`,
# a bare state dict) is someone else's and is refused before any of it is used.
MODEL_KEYS = {"model": dict, "obj_ids": list, "config": dict}
CHECKPOINT_KEYS = {"model": dict, "opt": dict, "sched": dict, "epoch": int, "history": list, "config": dict,
                   "torch_rng": torch.Tensor}


def load_weights(path: Path, dev, keys: dict = MODEL_KEYS, fix: str = "retrain with `datagen train`",
                 finite: bool = True) -> dict:
    """A checkpoint or model file: tensors and plain data only, with the keys and types `train` writes,
    and (`finite`) no NaN or infinite value in any tensor. torch's weights-only unpickler refuses any
    other object, so opening someone else's run folder never runs their code; `fix` ends the message of
    a file that is not ours."""
    try:
        obj = torch.load(path, map_location=dev, weights_only=True)
    except Exception as e:  # UnpicklingError, RuntimeError, EOFError, ...; a text file: KeyError or IndexError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        try:
            with open(path, "rb") as f:
                head = f.read(24)
        except OSError:
            head = b"PK"
        if not head.startswith((b"PK\x03\x04", b"\x80")):  # neither torch's zip archive nor a legacy pickle
            first = f"no torch file at all: it {'begins ' + repr(head) if head else 'is empty'}"
        raise DatagenError(f"{path}: not a datagen model or checkpoint, or corrupt ({first[:200]}); it is not "
                           f"loaded (files holding arbitrary Python objects could run code); {fix}") from None
    if not isinstance(obj, dict):
        raise DatagenError(f"{path}: holds a {type(obj).__name__}, not a datagen model or checkpoint (a dict with "
                           f"{', '.join(keys)}); {fix}")
    bad = [k for k, t in keys.items() if not isinstance(obj.get(k), t) or (t is int and isinstance(obj[k], bool))]
    if bad:
        raise DatagenError(f"{path}: not a datagen {'checkpoint' if 'opt' in keys else 'model'}: "
                           f"{', '.join(repr(k) for k in bad)} missing or of another type (keys found: "
                           f"{sorted(map(str, obj))[:8]}); {fix}")
    if finite:
        check_finite(obj, path, fix)
    return obj


def non_finite(obj, name: str = "") -> tuple[str, int, int] | None:
    """The first floating-point tensor (by its dotted name) in nested dicts and lists holding NaN or
    infinite values, with how many of how many; None when every value is finite."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() or obj.is_complex():
            bad = int((~torch.isfinite(obj)).sum())
            if bad:
                return name or "the tensor", bad, obj.numel()
        return None
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for k, v in items:
        found = non_finite(v, f"{name}.{k}" if name else str(k))
        if found:
            return found
    return None


def check_finite(obj, path: Path, fix: str) -> None:
    """Refuse weights (or optimiser state) holding NaN or inf: a network of them predicts NaN everywhere."""
    found = non_finite(obj)
    if found:
        where, bad, total = found
        raise DatagenError(f"{path}: tensor '{where}' holds {bad} NaN or infinite value(s) of {total}: the weights "
                           f"of a diverged or damaged training, not used; {fix}")


def load_state(model: nn.Module, state: dict, path: Path, fix: str) -> None:
    """Weights into `model` only when every tensor's name and shape is the network's own: a file for
    another network (or another object count) is named, not half-loaded."""
    own, theirs = model.state_dict(), state["model"]
    missing = sorted(set(own) - set(theirs))
    extra = sorted(set(theirs) - set(own), key=str)
    shapes = [k for k in own if k in theirs and (not isinstance(theirs[k], torch.Tensor)
                                                 or theirs[k].shape != own[k].shape)]
    if missing or extra or shapes:
        what = (f"{len(missing)} tensor(s) missing (e.g. {missing[0]})" if missing else
                f"{len(extra)} unknown tensor(s) (e.g. {extra[0]})" if extra else
                f"{shapes[0]} has shape {list(getattr(theirs[shapes[0]], 'shape', []))}, the network "
                f"{list(own[shapes[0]].shape)}")
        raise DatagenError(f"{path}: weights of another network ({what}); {fix}")
    model.load_state_dict(theirs)


def save_torch_atomic(obj, path: Path) -> None:
    """torch.save through the atomic writer: a full disk or a kill leaves the old file and no temporary."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(path, buf.getvalue())
