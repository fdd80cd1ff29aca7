"""Turning a checkpoint of the published training code into a loaded :class:`OmniUnet`.

All foreign-checkpoint handling lives in :func:`load_checkpoint`: reading with
``weights_only=True`` (a pickle carrying code is refused), unwrapping ``{"state_dict": ...}``
style containers, stripping ``module.`` prefixes, inferring the architecture from the
tensors, and a strict load whose failure names every missing, unexpected and mis-shaped key.

It fails closed: whatever the file or dict holds, the only error is a one-line
:class:`CheckpointError` naming the key or the reason. Refused: a path that is not a regular
file (directory, FIFO, device), an empty, truncated or non-torch file, a pickle carrying
code, anything but a dict of tensors (self-referencing or deeper than ``MAX_NESTING``
wrappers included), keys that collide once ``module.`` is stripped, sparse, quantized,
nested or meta tensors, complex or bool tensors, integer tensors where the model has
floating-point weights (and floating ones where it has integer buffers), a tensor of the
wrong rank or shape, non-finite weights ("key K holds N non-finite values"), weights beyond
the float32 range, and a ``relative_position_index`` that differs from the one the window
size defines. The expected shapes are those of the inferred model built on the ``meta``
device, so nothing is allocated for a checkpoint whose shapes do not match.
"""

from __future__ import annotations

import itertools
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from omniunet_edge.contract import MODALITIES, sha256_file
from omniunet_edge.errors import CheckpointError, one_line
from omniunet_edge.files import FileRefused, open_regular

from .model import OmniUnet, OmniUnetConfig

WRAPPER_KEYS = ("state_dict", "model", "net")
#: Containers (``{"state_dict": {"model": ...}}``) unwrapped at most this deep.
MAX_NESTING = 8
EXTRA_MODALITIES = ("depth", "thermal")


@dataclass(frozen=True)
class LoadedCheckpoint:
    model: OmniUnet
    #: sha256 of the checkpoint file, or None when a dict was given.
    sha256: str | None


def _read(path: Path) -> object:
    try:
        fd, st = open_regular(path)
    except FileRefused as exc:
        raise CheckpointError(one_line(f"checkpoint {path} {exc.reason}")) from None
    try:
        if st.st_size == 0:
            raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
        os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        try:
            with warnings.catch_warnings():  # torch warns about foreign pickle protocols: the error says it
                warnings.simplefilter("ignore", UserWarning)
                return torch.load(f, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            # torch's message suggests weights_only=False, which would run the file's code: not
            # repeated here. Name what the pickle wanted to call instead.
            text = str(exc)
            found = re.search(r"GLOBAL ([\w.]+)", text)
            detail = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", text, re.DOTALL)
            if found or detail or "weights only" in text.lower():
                what = (f"it calls {found.group(1)}" if found
                        else one_line(f"the safe loader stopped at: {detail.group(1)}", 160) if detail
                        else "it holds more than tensors")
                raise CheckpointError(
                    f"checkpoint {path} was refused without running it: not a plain tensor file ({what};"
                    " loaded with weights_only=True). Re-save it with torch.save(model.state_dict(), path)."
                ) from None
            raise CheckpointError(
                one_line(f"checkpoint {path} is not a PyTorch tensor file (truncated or corrupt?): {text}")
            ) from None
        except MemoryError:
            raise CheckpointError(f"checkpoint {path} is unreadable: it asks for more memory than there is") from None
        except Exception as exc:  # noqa: BLE001 - torch.load raises anything on a foreign file
            raise CheckpointError(
                one_line(f"checkpoint {path} is unreadable (truncated, corrupt or not a torch.save file?):"
                         f" {type(exc).__name__}: {one_line(str(exc), 200)}")
            ) from None


def _key(key: object) -> str:
    text = repr(key)
    return text if len(text) <= 80 else text[:77] + "..."


def unwrap_state_dict(obj: object) -> dict[str, torch.Tensor]:
    """The plain ``state_dict`` inside ``obj``: unwraps ``state_dict``/``model``/``net``
    containers (at most ``MAX_NESTING`` deep) and strips ``module.`` prefixes (DataParallel,
    DDP).

    Raises:
        CheckpointError: no dict of tensors inside, a non-string key, a value that is not a
            tensor, keys that collide without their ``module.`` prefix, or an empty dict.
    """
    seen: set[int] = set()
    while isinstance(obj, Mapping) and not all(isinstance(v, torch.Tensor) for v in obj.values()):
        if id(obj) in seen or len(seen) >= MAX_NESTING:
            raise CheckpointError(f"checkpoint wrappers nest more than {MAX_NESTING} deep or refer to themselves")
        seen.add(id(obj))
        inner = next((obj[k] for k in WRAPPER_KEYS if k in obj and isinstance(obj[k], Mapping)), None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint must hold a state_dict (a dict of tensors), got {type(obj).__name__}")
    sd: dict[str, torch.Tensor] = {}
    for key, value in obj.items():
        if not isinstance(key, str):
            raise CheckpointError(f"state_dict keys must be strings, got {_key(key)}")
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"state_dict entry {_key(key)} is a {type(value).__name__}, not a tensor")
        name = key
        while name.startswith("module."):
            name = name[len("module."):]
        if name in sd:
            raise CheckpointError(f"state_dict holds {_key(name)} twice (with and without a 'module.' prefix)")
        sd[name] = value
    if not sd:
        raise CheckpointError("checkpoint holds an empty state_dict")
    return sd


def check_tensors(sd: Mapping[str, torch.Tensor]) -> None:
    """Refuse tensors no trained OmniUnet holds: other layouts than dense, complex or bool
    dtypes, and NaN/inf floating-point values (the first such key is named)."""
    for key, t in sd.items():
        if t.is_sparse or t.layout != torch.strided:
            raise CheckpointError(f"key {_key(key)} is a {t.layout} tensor; a state_dict holds dense tensors")
        if t.is_quantized or t.is_nested or t.is_meta:
            what = "quantized" if t.is_quantized else "nested" if t.is_nested else "meta (no data)"
            raise CheckpointError(f"key {_key(key)} is a {what} tensor; a state_dict holds dense tensors with data")
        if t.is_complex() or t.dtype == torch.bool or not (t.is_floating_point() or _is_int(t.dtype)):
            raise CheckpointError(f"key {_key(key)} has dtype {t.dtype}; an OmniUnet holds real floating-point"
                                  " weights and integer buffers")
        if t.is_floating_point():
            bad = int((~torch.isfinite(t)).sum())
            if bad:
                raise CheckpointError(f"key {_key(key)} holds {bad} non-finite values (NaN or inf) of {t.numel()}")
            if t.dtype == torch.float64 and t.numel():
                over = int((t.abs() > torch.finfo(torch.float32).max).sum())
                if over:
                    raise CheckpointError(f"key {_key(key)} holds {over} values beyond the float32 range")


def _is_int(dtype: torch.dtype) -> bool:
    return dtype in (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def infer_config(sd: Mapping[str, torch.Tensor], extra_modality: str | None = None) -> OmniUnetConfig:
    """The architecture a state_dict was trained with, read from its keys and shapes.

    Args:
        sd: a plain state_dict.
        extra_modality: for a checkpoint with one extra tokenizer (``max_channels=4``),
            which sensor it was trained on, ``"depth"`` or ``"thermal"``; its keys cannot
            tell. Ignored otherwise.
    """

    def need(key: str, ndim: int) -> torch.Tensor:
        if key not in sd:
            raise CheckpointError(f"not an OmniUnet checkpoint: missing key {key!r}")
        if sd[key].dim() != ndim:
            raise CheckpointError(f"key {key!r} has shape {tuple(sd[key].shape)}; an OmniUnet has a {ndim}-d tensor there")
        if any(n == 0 for n in sd[key].shape):
            raise CheckpointError(f"key {key!r} has shape {tuple(sd[key].shape)}, with no elements")
        return sd[key]

    n_classes = int(need("outc.conv.weight", 4).shape[0])
    embed_dim = int(need("trunk.patch_embed.proj.weight", 5).shape[0])
    n_extra = sum(f"trunk.add_patch_embed_{i}.proj.weight" in sd for i in range(2))
    if "trunk.add_patch_embed_1.proj.weight" in sd and "trunk.add_patch_embed_0.proj.weight" not in sd:
        raise CheckpointError("checkpoint has add_patch_embed_1 but not add_patch_embed_0")
    if n_extra == 0:
        modalities: tuple[str, ...] = ("rgb",)
    elif n_extra == 2:
        modalities = MODALITIES
    else:
        if extra_modality not in EXTRA_MODALITIES:
            raise CheckpointError(
                "checkpoint has one extra tokenizer (max_channels=4): say whether it was trained"
                f" on depth or thermal (extra_modality / --extra-modality), got {extra_modality!r}"
            )
        modalities = ("rgb", extra_modality)

    blocks: dict[int, set[int]] = {}
    for key in sd:
        m = re.match(r"trunk\.layers\.(\d+)\.blocks\.(\d+)\.", key)
        if m:
            blocks.setdefault(int(m.group(1)), set()).add(int(m.group(2)))
    if not blocks or sorted(blocks) != list(range(len(blocks))):
        shown = sorted(blocks)
        shown_text = str(shown) if len(shown) <= 10 else f"{shown[:10]}... ({len(shown)} in all)"
        raise CheckpointError(f"not an OmniUnet checkpoint: trunk stages found {shown_text}")
    for i in sorted(blocks):
        if blocks[i] != set(range(len(blocks[i]))):
            gaps = list(itertools.islice((b for b in itertools.count() if b not in blocks[i]), 10))
            raise CheckpointError(f"not an OmniUnet checkpoint: trunk stage {i} lacks blocks {gaps[:10]}"
                                  f" (it has blocks up to {max(blocks[i])})")
    depths = tuple(max(blocks[i]) + 1 for i in range(len(blocks)))
    heads = tuple(
        int(need(f"trunk.layers.{i}.blocks.0.attn.relative_position_bias_table", 2).shape[-1]) for i in range(len(blocks))
    )
    cfg = OmniUnetConfig(n_classes=n_classes, modalities=modalities, embed_dim=embed_dim, depths=depths, num_heads=heads)
    return cfg


def check_keys(model: torch.nn.Module, sd: Mapping[str, torch.Tensor]) -> None:
    """Raise one :class:`CheckpointError` naming every missing, unexpected and mis-shaped key,
    and the first key whose kind (floating point or integer) differs from the model's.
    ``model`` may live on the ``meta`` device (only shapes and dtypes are read)."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in sd]
    unexpected = [_key(k)[1:-1] for k in sd if k not in expected]
    misshaped = [
        f"{k}: checkpoint {tuple(sd[k].shape)}, model {tuple(expected[k].shape)}"
        for k in expected
        if k in sd and tuple(sd[k].shape) != tuple(expected[k].shape)
    ]
    problems = []
    for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
        if items:
            shown = ", ".join(items[:10]) + (f", ... ({len(items)} in all)" if len(items) > 10 else "")
            problems.append(f"{title} keys: {shown}")
    if problems:
        raise CheckpointError(one_line("checkpoint does not match the OmniUnet it describes: " + "; ".join(problems),
                                       limit=2000))
    for k, want in expected.items():
        if want.is_floating_point() and not sd[k].is_floating_point():
            raise CheckpointError(f"key {k!r} has dtype {sd[k].dtype}; the model needs floating-point weights there")
        if not want.is_floating_point() and sd[k].is_floating_point():
            raise CheckpointError(f"key {k!r} has dtype {sd[k].dtype}; the model has an integer buffer"
                                  f" ({want.dtype}) there")


def load_checkpoint(source: str | Path | Mapping[str, object], *, extra_modality: str | None = None) -> LoadedCheckpoint:
    """Load a published-code checkpoint (path or dict) into an eval-mode :class:`OmniUnet`.

    Accepts a plain ``state_dict``, one wrapped under ``state_dict``/``model``/``net``, and
    ``module.``-prefixed keys. The number of classes, the modalities, the widths, depths and
    heads are read from the tensors.

    Raises:
        CheckpointError: unreadable file, code in the pickle, not a state_dict, or keys and
            shapes that do not form an OmniUnet.
    """
    sha = None
    if isinstance(source, (str, Path)):
        path = Path(source)
        obj = _read(path)
        sha = sha256_file(path)
    else:
        obj = source
    sd = unwrap_state_dict(obj)
    check_tensors(sd)
    try:
        cfg = infer_config(sd, extra_modality)
        # Shapes and dtypes first, on the meta device: nothing is allocated for a checkpoint
        # whose tensors do not form the model its keys describe.
        with torch.device("meta"):
            skeleton = OmniUnet(cfg)
    except (ValueError, ZeroDivisionError, OverflowError) as exc:
        raise CheckpointError(one_line(f"checkpoint describes no valid OmniUnet: {type(exc).__name__}: {exc}")) from None
    check_keys(skeleton, sd)
    del skeleton
    model = OmniUnet(cfg)
    own = model.state_dict()
    for k, v in own.items():
        if k.endswith("relative_position_index") and not torch.equal(sd[k].to(v.dtype), v):
            raise CheckpointError(f"key {k!r} differs from the index the window size {cfg.window_size} defines")
    floats = {k: v.float() if v.is_floating_point() else v.to(own[k].dtype) for k, v in sd.items()}
    try:
        model.load_state_dict(floats, strict=True)
    except RuntimeError as exc:  # check_keys should have said it; never a multi-line traceback
        raise CheckpointError(one_line(f"checkpoint does not load into the OmniUnet it describes: {exc}")) from None
    return LoadedCheckpoint(model.eval(), sha)
