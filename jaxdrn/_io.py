"""Saving and loading DRNs and training checkpoints: equinox serialisation behind a JSON header.

File layout: a magic line `JAXDRN-FILE 1`, one line of JSON (kind, jaxdrn version, the model's
configuration and scaling, and for each payload section its length and SHA-256), then the sections
(`eqx.tree_serialise_leaves` bytes). The digests make a truncated or corrupted file a clear error
rather than garbage weights. Writes are atomic: a temporary file in the target's folder, fsync,
`os.replace`, so a crash or kill leaves either the previous file or the new one, never half of one.
"""

import hashlib
import io
import json
import os
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp

from ._drn import DRN
from ._version import __version__

MAGIC = b"JAXDRN-FILE 1\n"


def model_config(model: DRN) -> dict:
    """The static configuration of a DRN as JSON-friendly values.

    **Arguments:**
    - `model`: the network.

    **Returns:** a dict that `DRN(**config, key=...)` accepts (plus "dtype").
    """
    return {
        "hidden": model.hidden,
        "n_in": model.n_in,
        "n_out": model.n_out,
        "input_delays": list(model.input_delays),
        "feedback_delays": list(model.feedback_delays),
        "input_scaling": None if model.input_scaling is None else list(model.input_scaling),
        "output_scaling": None if model.output_scaling is None else list(model.output_scaling),
        "dtype": str(model.w1.dtype),
    }


def _template(config: dict) -> DRN:
    cfg = dict(config)
    dtype = cfg.pop("dtype")
    return DRN(**cfg, key=jax.random.PRNGKey(0), dtype=jnp.dtype(dtype))


def _fsync(fd: int) -> None:
    os.fsync(fd)


def _fspath(path) -> str:
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"`path` must be a str or os.PathLike; got {type(path).__name__}.")
    path = os.fspath(path)
    if os.path.isdir(path):
        raise IsADirectoryError(f"`path`: {path!r} is a folder; give a file name.")
    return path


def _atomic_write(path, blob: bytes) -> None:
    path = _fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"`path`: folder {folder!r} does not exist.")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".jaxdrn", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
            f.flush()
            _fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _serialise(tree) -> bytes:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    return buf.getvalue()


def _pack(header: dict, sections: dict) -> bytes:
    header = dict(header)
    header["sections"] = [
        {"name": k, "length": len(v), "sha256": hashlib.sha256(v).hexdigest()}
        for k, v in sections.items()
    ]
    header["jaxdrn_version"] = __version__
    return MAGIC + json.dumps(header).encode() + b"\n" + b"".join(sections.values())


def _unpack(path) -> tuple[dict, dict]:
    path = _fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"`path`: no such file {path!r}.")
    with open(path, "rb") as f:
        blob = f.read()
    if not blob.startswith(MAGIC):
        raise ValueError(f"{path!r} is not a jaxdrn file (missing the JAXDRN-FILE header).")
    end = blob.find(b"\n", len(MAGIC))
    try:
        header = json.loads(blob[len(MAGIC) : end].decode()) if end > 0 else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        header = None
    sections_ok = isinstance(header, dict) and isinstance(header.get("sections"), list)
    if sections_ok:  # every entry must be readable below (a hand-edited header may not be)
        keys = ("name", "length", "sha256")
        sections_ok = all(isinstance(sec, dict) and all(k in sec for k in keys)
                          for sec in header["sections"])  # fmt: skip
    if not sections_ok:
        raise ValueError(f"{path!r}: corrupt or truncated jaxdrn header.")
    sections, pos = {}, end + 1
    for sec in header["sections"]:
        chunk = blob[pos : pos + sec["length"]]
        if len(chunk) != sec["length"]:
            raise ValueError(
                f"{path!r} is truncated: section {sec['name']!r} has {len(chunk)} of "
                f"{sec['length']} bytes."
            )
        if hashlib.sha256(chunk).hexdigest() != sec["sha256"]:
            raise ValueError(f"{path!r} is corrupt: checksum of section {sec['name']!r} differs.")
        sections[sec["name"]] = chunk
        pos += sec["length"]
    return header, sections


def _deserialise(path, blob: bytes, like, what: str):
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(blob), like)
    except Exception as err:  # shapes/dtypes that do not match the header's configuration
        raise ValueError(f"{path!r}: the stored {what} does not match its header ({err}).") from err


def save_model(path, model: DRN) -> None:
    """Write a DRN (weights, configuration, scaling) to `path` atomically.

    **Arguments:**
    - `path`: file path (its folder must exist).
    - `model`: the network.

    **Returns:** None.
    """
    if not isinstance(model, DRN):
        raise TypeError(f"`model` must be a jaxdrn.DRN; got {type(model).__name__}.")
    header = {"kind": "model", "model": model_config(model)}
    _atomic_write(path, _pack(header, {"model": _serialise(model)}))


def load_model(path) -> DRN:
    """Read a DRN written by `save_model` (or the best model of a `fit` checkpoint).

    **Arguments:**
    - `path`: file path.

    **Returns:** the `DRN`. Raises FileNotFoundError for a missing file and ValueError for a
    foreign, truncated, corrupt or mismatched one.
    """
    header, sections = _unpack(path)
    if header.get("kind") not in ("model", "checkpoint") or "model" not in sections:
        kind = header.get("kind")
        raise ValueError(f"{os.fspath(path)!r} holds no jaxdrn model (kind {kind!r}).")
    try:
        like = _template(header["model"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{os.fspath(path)!r}: invalid model configuration ({err}).") from err
    return _deserialise(path, sections["model"], like, "model")


def write_checkpoint(
    path, state, times: list, options: dict, fingerprint: dict, model=None
) -> None:
    """Write a training state, the settings and (optionally) the best model to `path` atomically.

    **Arguments:**

    - `path`: file path.
    - `state`: a `TrainState` (possibly with a leading member axis).
    - `times`: cumulative wall times recorded so far.
    - `options`: the engine's settings as JSON-able values (compared on resume).
    - `fingerprint`: the problem's `fingerprint()` (compared on resume).
    - `model`: None, or a (config, model) pair (`AbstractProblem.checkpoint_model`): stored so
        that `load_model` reads the best model of the checkpoint.

    **Returns:**

    None.
    """
    header = {
        "kind": "checkpoint",
        "problem": fingerprint,
        "options": options,
        "shape": list(state.x.shape),
        "times": list(times),
    }
    sections = {"state": _serialise(state)}
    if model is not None:
        header["model"] = model[0]
        sections = {"model": _serialise(model[1]), **sections}
    _atomic_write(path, _pack(header, sections))


def read_checkpoint(path, like_state, options: dict, fingerprint: dict):
    """Read a checkpoint for resuming, checking it was written for this problem and settings.

    **Arguments:**

    - `path`: file path.
    - `like_state`: a `TrainState` of the expected structure (the fresh initial state).
    - `options`: the settings of the resumed run (as for `write_checkpoint`).
    - `fingerprint`: the problem's `fingerprint()`.

    **Returns:**

    (state, times).
    """
    header, sections = _unpack(path)
    if header.get("kind") != "checkpoint" or "state" not in sections:
        raise ValueError(f"`resume`: {os.fspath(path)!r} is not a training checkpoint.")
    if header.get("problem") != fingerprint:
        raise ValueError(
            f"`resume`: checkpoint was written for problem {header.get('problem')}, "
            f"not {fingerprint}."
        )
    stored = header.get("options", {})
    if stored != options:
        keys = sorted(set(stored) | set(options))
        diff = {k: (stored.get(k), options.get(k)) for k in keys if stored.get(k) != options.get(k)}
        raise ValueError(f"`resume`: checkpoint options differ (stored, given): {diff}.")
    if header["shape"] != list(like_state.x.shape):
        raise ValueError(f"`resume`: checkpoint holds state of shape {header['shape']}.")
    return _deserialise(path, sections["state"], like_state, "state"), list(header["times"])
