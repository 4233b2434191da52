"""Co-MTP checkpoints: save, load with compatibility checks, and the shipped pretrained model.

    save_checkpoint(path, model, meta={...})            # weights + config + metadata (+ optimiser state)
    model, ckpt = load_model(path)                        # CheckpointError on any mismatch
    predictor = load_pretrained()                         # the shipped small model, trained on simulated data
    predictor.checkpoint["meta"]["eval"]                  # its evaluation report

A checkpoint is a ``torch.save`` dict of plain types and tensors, read back with
``weights_only=True`` (no code runs on load):

    format          "coplan.comtp"
    format_version  ``FORMAT_VERSION``: bumped whenever the model's parameters or the meaning
                    of its inputs change; a checkpoint of another version is refused
    config          ``CoMTPConfig.to_dict()``; ``fingerprint`` its hash (integrity check)
    state_dict      the model's weights
    weights_sha256  ``weights_checksum(state_dict)``: SHA-256 over every tensor's name, dtype,
                    shape and bytes, names sorted (integrity check of the weights). A file
                    without it (saved before it existed) loads with a ``CheckpointWarning``;
                    ``python bench/stamp_checkpoint.py CKPT...`` adds it in place
    meta            training config, data (roots, seeds), metrics, evaluation report ...
    training        optional: optimiser / scheduler / RNG states, epoch, step (for resume)
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from pathlib import Path
from typing import Any, Mapping

import torch

from coplan.errors import ConfigError, CoplanWarning
from predictors.comtp.config import CoMTPConfig
from predictors.comtp.model import CoMTPModel

FORMAT = "coplan.comtp"
FORMAT_VERSION = 1
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
# name -> file in PRETRAINED_DIR: the full small model, and the infrastructure-only one whose predictions
# can be the full model's "others' future" input (``InfraModelSource``)
PRETRAINED = {"small": "comtp_small_sim.pt", "infra_only": "comtp_infra_only_sim.pt"}


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used: unreadable, another format version, config or weights mismatch,
    weights that fail their checksum or have another dtype than the model's."""


class CheckpointWarning(CoplanWarning):
    """A checkpoint was loaded without a weights checksum to verify (saved before ``weights_sha256``
    existed): stamp it with ``python bench/stamp_checkpoint.py CKPT``. Also carries what ``torch.load``
    warned about while reading a file (e.g. an unexpected pickle protocol), naming the file."""


def weights_checksum(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of a state dict: for each tensor, names sorted, its name, dtype, shape and raw bytes.

    Independent of the device and of the dict's order; any changed bit of any weight changes it.
    """
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name]
        if not isinstance(tensor, torch.Tensor):
            raise CheckpointError(f"state_dict entry {name!r} is a {type(tensor).__name__}, not a tensor")
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: str | Path, model: CoMTPModel, *, meta: dict | None = None,
                    training: dict | None = None) -> Path:
    """Write ``model`` (weights + config) with ``meta`` (JSON-ready) and optional ``training`` state, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = getattr(model, "module", model)  # DistributedDataParallel
    blob = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": model.config.to_dict(),
            "fingerprint": model.config.fingerprint(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "meta": json.loads(json.dumps(meta or {}, default=str))}
    blob["weights_sha256"] = weights_checksum(blob["state_dict"])
    if training is not None:
        blob["training"] = training
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and check a checkpoint: format, version, config fingerprint and weights checksum; see ``load_model``.

    Raises:
        CheckpointError: unreadable or foreign file, another format version, a missing field, a
            config that fails its fingerprint, weights that fail ``weights_sha256``.
    Warns:
        CheckpointWarning: the file has no ``weights_sha256`` (saved before it existed): its
            weights cannot be verified.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    with warnings.catch_warnings(record=True) as torch_warnings:  # e.g. "pickle protocol 88" of a damaged file
        warnings.simplefilter("always")
        try:
            blob = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt or foreign files
            raise CheckpointError(f"{path}: not a readable Co-MTP checkpoint ({type(exc).__name__}: {exc})") from exc
    for w in torch_warnings:  # the checks below decide; the caller still hears what torch said
        warnings.warn(f"{path}: torch.load warned: {w.message}", CheckpointWarning, stacklevel=2)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: field 'format' is {blob.get('format') if isinstance(blob, dict) else None!r}, "
                              f"expected {FORMAT!r} (not a coplan Co-MTP checkpoint)")
    version = blob.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: field 'format_version' is {version!r} but this code reads version "
                              f"{FORMAT_VERSION}; the model's code changed since it was saved: retrain it, or "
                              f"install the coplan version that wrote it")
    for name in ("config", "fingerprint", "state_dict"):
        if name not in blob:
            raise CheckpointError(f"{path}: field {name!r} is missing")
    try:
        config = CoMTPConfig.from_dict(blob["config"])
    except Exception as exc:  # noqa: BLE001 -- untrusted file content: any value may fail CoMTPConfig's checks
        raise CheckpointError(f"{path}: field 'config' does not describe a CoMTPConfig of this version "
                              f"({type(exc).__name__}: {exc})") from exc
    if config.fingerprint() != blob["fingerprint"]:
        raise CheckpointError(f"{path}: field 'fingerprint' {blob['fingerprint']} does not match its config "
                              f"({config.fingerprint()}): the file was edited or corrupted")
    _check_weights(path, blob)
    blob["config_object"] = config
    return blob


def _check_weights(path: Path, blob: dict) -> None:
    """The state dict's tensors against the stored ``weights_sha256`` (a warning where there is none)."""
    state = blob["state_dict"]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: field 'state_dict' is a {type(state).__name__}, expected a dict of tensors")
    stored = blob.get("weights_sha256")
    if stored is None:
        warnings.warn(f"{path}: no 'weights_sha256' checksum (saved before checksums existed), so its weights "
                      f"cannot be verified; add one with: python bench/stamp_checkpoint.py {path}",
                      CheckpointWarning, stacklevel=3)
        return
    try:
        actual = weights_checksum(state)
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: field 'state_dict': {exc}") from None
    if actual != stored:
        raise CheckpointError(f"{path}: field 'weights_sha256' is {str(stored)[:16]}... but the weights hash to "
                              f"{actual[:16]}...: the weights were changed or corrupted after saving")


def load_model(path: str | Path, *, expect: CoMTPConfig | None = None, map_location: str | torch.device = "cpu"
               ) -> tuple[CoMTPModel, dict[str, Any]]:
    """(model with the checkpoint's weights, the checkpoint dict).

    ``expect``: refuse a checkpoint whose config differs (the differing fields are named).
    Raises ``CheckpointError`` on everything ``read_checkpoint`` refuses, a config mismatch, or
    weights that do not fit the model built from the config (missing / unexpected / misshapen
    tensors, another dtype than the model's: nothing is cast; NaN or infinite values). Warns ``CheckpointWarning``
    for a file without a weights checksum.
    """
    blob = read_checkpoint(path, map_location=map_location)
    config: CoMTPConfig = blob["config_object"]
    if expect is not None and expect != config:
        diff = [f.name for f in dataclasses.fields(CoMTPConfig) if getattr(expect, f.name) != getattr(config, f.name)]
        raise CheckpointError(f"{path}: field 'config' differs from the expected config in {diff}")
    model = CoMTPModel(config)
    own = model.state_dict()
    state = blob["state_dict"]
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    misshapen = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or misshapen:
        raise CheckpointError(f"{path}: field 'state_dict' does not fit CoMTPModel({config.variant}): missing "
                              f"{missing[:5]}, unexpected {unexpected[:5]}, misshapen {misshapen[:5]}")
    # load_state_dict would cast silently (float16 -> float32 loses nothing visible, int64 -> float32 is garbage)
    retyped = sorted(k for k in own if own[k].dtype != state[k].dtype)
    if retyped:
        k = retyped[0]
        raise CheckpointError(f"{path}: field 'state_dict' tensor {k!r} is {state[k].dtype} but CoMTPModel has "
                              f"{own[k].dtype} ({len(retyped)} such tensors: {retyped[:5]})")
    non_finite = sorted(k for k in own if state[k].is_floating_point() and not bool(torch.isfinite(state[k]).all()))
    if non_finite:
        raise CheckpointError(f"{path}: field 'state_dict' tensor {non_finite[0]!r} holds NaN or infinite values "
                              f"({len(non_finite)} such tensors: {non_finite[:5]})")
    model.load_state_dict(state)
    return model.eval(), blob


def stamp_checkpoint(path: str | Path) -> bool:
    """Add ``weights_sha256`` to a checkpoint saved without it, in place (atomically); True if it was added.

    The file must pass every other check first (format, version, config fingerprint, weights that
    fit the model with its dtypes): a checksum only vouches for weights that were already right.
    A file that has a checksum is verified and left as it is (False).

    Raises:
        CheckpointError: what ``load_model`` refuses, including a stored checksum that does not match.
    """
    path = Path(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CheckpointWarning)
        load_model(path)
    if not any(issubclass(w.category, CheckpointWarning) for w in caught):
        return False
    blob = torch.load(path, map_location="cpu", weights_only=True)
    blob["weights_sha256"] = weights_checksum(blob["state_dict"])
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        load_model(path)  # the stamped file verifies
    return True


def pretrained_path(name: str = "small") -> Path:
    """Path of a shipped checkpoint (``PRETRAINED``)."""
    if name not in PRETRAINED:
        raise CheckpointError(f"no pretrained Co-MTP named {name!r}; available: {sorted(PRETRAINED)}")
    path = PRETRAINED_DIR / PRETRAINED[name]
    if not path.is_file():
        raise CheckpointError(f"{path}: the shipped checkpoint is missing from this installation "
                              f"(package data not installed?)")
    return path


def load_pretrained(name: str = "small", *, path: str | Path | None = None, device: str | torch.device = "cpu",
                    refine: bool = True, others_future=None):
    """The shipped Co-MTP (or the checkpoint at ``path``) as a ``CoMTPPredictor``.

    ``name="small"``: the small config trained on simulated SUMO data (its training config,
    data seeds and evaluation report are in ``predictor.checkpoint["meta"]``);
    ``name="infra_only"``: the small infrastructure-only variant, for ``InfraModelSource``.
    ``others_future``: the others'-future source (default: ``scene.infra_prediction``).
    """
    from predictors.comtp.predictor import CoMTPPredictor

    model, blob = load_model(path if path is not None else pretrained_path(name), map_location=device)
    predictor = CoMTPPredictor(model, others_future=others_future, device=device, refine=refine)
    blob.pop("training", None)
    predictor.checkpoint = blob
    return predictor


__all__ = ["FORMAT", "FORMAT_VERSION", "CheckpointError", "CheckpointWarning", "save_checkpoint", "read_checkpoint",
           "load_model", "load_pretrained", "pretrained_path", "stamp_checkpoint", "weights_checksum"]
