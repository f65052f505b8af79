"""Saving and loading models and training checkpoints: equinox serialisation behind a JSON header.

File layout: a magic line `JAXDRN-FILE 1`, one line of JSON (the header), then the payload
sections (`eqx.tree_serialise_leaves` bytes). The header holds:

- `"kind"`: what the file is, `"model"` (from `save_model`) or `"checkpoint"` (from training);
- `"model_kind"`: the model type, a name in the registry below (`"drn"`; files written by
  jaxdrn 0.1 have no such field and are DRNs);
- `"model"`: the model's configuration (for a DRN: hidden, n_in, n_out, delays, scaling, dtype);
- `"members"`: K for an ensemble of K stacked models (`init_ensemble`, `EnsembleResult.models`);
  absent for one model;
- `"sections"`: for each payload section its name, length and SHA-256;
- `"jaxdrn_version"`, `"format"` (2), and `"header_sha256"`: the SHA-256 of the canonical JSON of
  every other header field, so that the digests cover the whole file.

Reading checks everything before anything is built: the header digest, every header field (types,
ranges, the known keys), the section digests and lengths, and that the sections hold at least the
bytes the configuration needs (a header claiming 10^9 hidden neurons is refused before any
allocation). A truncated, corrupted or hand-edited file is a clear ValueError, never garbage
weights or another network. Files of jaxdrn 0.1 (no header digest) still load, with every field
validated.

Writes are atomic: a temporary file in the target's folder, fsync, `os.replace`, so a crash or kill
leaves either the previous file or the new one, never half of one. The new file gets the mode an
ordinary `open()` would give it (0666 less the umask), or keeps the mode of the file it replaces.
In a multi-process JAX run (`jax.process_count() > 1`) only process 0 writes (models and
checkpoints alike; the others return without writing), so a shared file system sees one writer.

**Other model types.** `register_model_kind(name, cls, config=..., check=..., template=...)`
teaches `save_model`/`load_model` a new model class: `config(model)` returns its static
configuration as JSON values, `check(config)` validates a configuration read from a file
(raising TypeError/ValueError; returning it, normalised), and `template(config)` builds a model of
that configuration (any weights) for `eqx.tree_deserialise_leaves` to fill. The DRN is registered
as `"drn"` below; a hybrid (physics + DRN) model registers its own kind the same way.
"""

import dataclasses
import hashlib
import io
import json
import math
import os
import tempfile
import threading
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._drn import DRN
from ._version import __version__

MAGIC = b"JAXDRN-FILE 1\n"
FORMAT = 2  # 1: jaxdrn 0.1 (no header digest, no model_kind); 2: header digest, model kinds
_DIGEST = "header_sha256"
_FLOAT_DTYPES = ("float16", "bfloat16", "float32", "float64")


# --------------------------------------------------------------------------------------------------
# the model-kind registry
@dataclasses.dataclass(frozen=True)
class ModelKind:
    """How `save_model`/`load_model` handle one model class (see `register_model_kind`).

    **Attributes:**

    - `name`: the header's `"model_kind"`.
    - `cls`: the model class (`isinstance` selects the kind when saving).
    - `config`: `config(model) -> dict` of JSON values.
    - `check`: `check(config) -> config`, raising TypeError/ValueError for an invalid one.
    - `template`: `template(config) -> model` with the right structure, shapes and dtypes.
    """

    name: str
    cls: type
    config: Callable[[Any], dict]
    check: Callable[[dict], dict]
    template: Callable[[dict], Any]


_KINDS: dict[str, ModelKind] = {}


def register_model_kind(name: str, cls: type, *, config, template, check=None) -> None:
    """Register a model class with `save_model`/`load_model`.

    **Arguments:**

    - `name`: the kind's name, stored in the file header (a non-empty string; registering a name
        again replaces it).
    - `cls`: the model class.
    - `config`: `config(model) -> dict`: the static configuration as JSON-friendly values.
    - `template`: `template(config) -> model`: a model of that configuration (weights arbitrary).
    - `check`: `check(config) -> config`: validate a configuration read from a file (types,
        ranges), raising TypeError or ValueError; default: no check beyond `template`'s own.

    **Returns:**

    None.
    """
    if not isinstance(name, str) or not name:
        raise TypeError(f"`name` must be a non-empty string; got {name!r}.")
    if not isinstance(cls, type):
        raise TypeError(f"`cls` must be a class; got {cls!r}.")
    for arg, fn in (("config", config), ("template", template), ("check", check)):
        if fn is not None and not callable(fn):
            raise TypeError(f"`{arg}` must be callable; got {fn!r}.")
    _KINDS[name] = ModelKind(name, cls, config, check or (lambda c: c), template)


def _kind_of(model) -> ModelKind:
    exact = [k for k in _KINDS.values() if type(model) is k.cls]
    found = exact or [k for k in _KINDS.values() if isinstance(model, k.cls)]
    if not found:
        names = ", ".join(k.cls.__name__ for k in _KINDS.values())
        raise TypeError(
            f"`model` must be a jaxdrn model ({names}, or a registered kind); got "
            f"{type(model).__name__}."
        )
    return found[0]


# --------------------------------------------------------------------------------------------------
# the DRN kind
def model_config(model: DRN) -> dict:
    """The static configuration of a DRN as JSON-friendly values.

    **Arguments:**

    - `model`: the network.

    **Returns:**

    A dict that `DRN(**config, key=...)` accepts (plus "dtype").
    """
    cfg = {
        "hidden": model.hidden,
        "n_in": model.n_in,
        "n_out": model.n_out,
        "input_delays": list(model.input_delays),
        "feedback_delays": list(model.feedback_delays),
        "input_scaling": None if model.input_scaling is None else list(model.input_scaling),
        "output_scaling": None if model.output_scaling is None else list(model.output_scaling),
        "dtype": str(model.w1.dtype),
    }
    if model.output_bounds is not None:
        # written only when set, so a model without bounds saves exactly as before
        cfg["output_bounds"] = [list(b) for b in model.output_bounds]
    return cfg


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_drn_config(cfg) -> dict:
    if not isinstance(cfg, dict):
        raise TypeError(f"the configuration must be a JSON object; got {type(cfg).__name__}")
    keys = {"hidden", "n_in", "n_out", "input_delays", "feedback_delays", "input_scaling",
            "output_scaling", "dtype"}  # fmt: skip
    optional = {"output_bounds"}  # absent in files written before it existed
    if not keys <= set(cfg) <= keys | optional:
        missing, extra = sorted(keys - set(cfg)), sorted(set(cfg) - keys - optional)
        raise ValueError(f"the DRN configuration lacks {missing} / has unknown fields {extra}")
    for k in ("hidden", "n_in", "n_out"):
        if not _is_int(cfg[k]) or cfg[k] < 1:
            raise ValueError(f"{k!r} must be an integer >= 1; got {cfg[k]!r}")
    for k, low in (("input_delays", 0), ("feedback_delays", 1)):
        d = cfg[k]
        if not isinstance(d, list) or not d or not all(_is_int(v) and v >= low for v in d):
            raise ValueError(f"{k!r} must be a non-empty list of integers >= {low}; got {d!r}")
    for k, n in (("input_scaling", cfg["n_in"]), ("output_scaling", cfg["n_out"])):
        sc = cfg[k]
        if sc is None:
            continue
        ok = isinstance(sc, list) and len(sc) == 2
        ok = ok and all(isinstance(p, list) and len(p) == n and all(map(_is_num, p)) for p in sc)
        if not ok or any(v <= 0 for v in sc[1]):
            raise ValueError(
                f"{k!r} must be null or [offsets, scales] of {n} finite numbers each (scales "
                f"> 0); got {sc!r}"
            )
    bounds = cfg.get("output_bounds")
    if bounds is not None:
        n = cfg["n_out"]
        ok = isinstance(bounds, list) and len(bounds) == 2
        ok = ok and all(
            isinstance(p, list) and len(p) == n and all(map(_is_num, p)) for p in bounds
        )
        if not ok or any(lo >= hi for lo, hi in zip(*bounds, strict=True)):
            raise ValueError(
                f"'output_bounds' must be null or [lower, upper] of {n} finite numbers each "
                f"(lower < upper); got {bounds!r}"
            )
    if cfg["dtype"] not in _FLOAT_DTYPES:
        raise ValueError(f"'dtype' must be one of {_FLOAT_DTYPES}; got {cfg['dtype']!r}")
    return cfg


def _template(config: dict) -> DRN:
    cfg = dict(config)
    dtype = cfg.pop("dtype")
    return DRN(**cfg, key=jax.random.PRNGKey(0), dtype=jnp.dtype(dtype))


register_model_kind("drn", DRN, config=model_config, template=_template, check=_check_drn_config)


# --------------------------------------------------------------------------------------------------
# atomic, permission-preserving writes
def _fsync(fd: int) -> None:
    os.fsync(fd)


def _fspath(path) -> str:
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"`path` must be a str, bytes or os.PathLike; got {type(path).__name__}.")
    path = os.fsdecode(os.fspath(path))
    if os.path.isdir(path):
        raise IsADirectoryError(f"`path`: {path!r} is a folder; give a file name.")
    return path


_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-wide and racy)
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o022)
        os.umask(old)
    return old


def _writes_here() -> bool:
    # One writer per file in a multi-process run: process 0.
    return jax.process_count() == 1 or jax.process_index() == 0


def _atomic_write(path, blob: bytes) -> None:
    path = _fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"`path`: folder {folder!r} does not exist.")
    if not _writes_here():
        return
    try:
        mode = os.stat(path).st_mode & 0o7777  # an overwritten file keeps its mode
    except OSError:
        mode = 0o666 & ~_umask()  # as open(path, "wb") would create it
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".jaxdrn", dir=folder)  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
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


# --------------------------------------------------------------------------------------------------
# packing and unpacking
def _serialise(tree) -> bytes:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    return buf.getvalue()


def _canonical(header: dict) -> bytes:
    body = {k: v for k, v in header.items() if k != _DIGEST}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _pack(header: dict, sections: dict) -> bytes:
    header = dict(header)
    header["sections"] = [
        {"name": k, "length": len(v), "sha256": hashlib.sha256(v).hexdigest()}
        for k, v in sections.items()
    ]
    header["jaxdrn_version"] = __version__
    header["format"] = FORMAT
    header[_DIGEST] = hashlib.sha256(_canonical(header)).hexdigest()
    return MAGIC + json.dumps(header).encode() + b"\n" + b"".join(sections.values())


def _is_sha256(x) -> bool:
    return isinstance(x, str) and len(x) == 64 and all(c in "0123456789abcdef" for c in x)


def _check_sections(header) -> str | None:
    """What is wrong with the header's section table, or None."""
    if not isinstance(header, dict):
        return "the header is not a JSON object"
    secs = header.get("sections")
    if not isinstance(secs, list):
        return "'sections' is missing or not a list"
    for i, sec in enumerate(secs):
        if not isinstance(sec, dict) or set(sec) != {"name", "length", "sha256"}:
            return f"section {i} must have exactly 'name', 'length' and 'sha256'"
        if not isinstance(sec["name"], str):
            return f"section {i}: 'name' must be a string; got {sec['name']!r}"
        if not _is_int(sec["length"]) or sec["length"] < 0:
            return f"section {i}: 'length' must be an integer >= 0; got {sec['length']!r}"
        if not _is_sha256(sec["sha256"]):
            return f"section {i}: 'sha256' must be 64 hex digits; got {sec['sha256']!r}"
    names = [sec["name"] for sec in secs]
    if len(set(names)) != len(names):
        return f"section names repeat: {names}"
    return None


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
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        header = None
    problem = _check_sections(header)
    if problem is not None:
        raise ValueError(f"{path!r}: corrupt or truncated jaxdrn header ({problem}).")
    if _DIGEST in header or "format" in header:  # written by jaxdrn > 0.1: the digest must match
        try:
            ok = hashlib.sha256(_canonical(header)).hexdigest() == header.get(_DIGEST)
        except (TypeError, ValueError):  # NaN or other values JSON would not write
            ok = False
        if not ok:
            raise ValueError(
                f"{path!r} is corrupt: the header's checksum differs (the header was changed "
                "after writing)."
            )
        if header.get("format") != FORMAT:
            raise ValueError(
                f"{path!r}: file format {header.get('format')!r} is not supported by this "
                f"jaxdrn (format {FORMAT}); upgrade jaxdrn."
            )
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
    if pos != len(blob):
        raise ValueError(f"{path!r} is corrupt: {len(blob) - pos} unexpected bytes after the data.")
    return header, sections


def _deserialise(path, blob: bytes, like, what: str):
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(blob), like)
    except Exception as err:  # shapes/dtypes that do not match the header's configuration
        raise ValueError(f"{path!r}: the stored {what} does not match its header ({err}).") from err


# --------------------------------------------------------------------------------------------------
# models
def _arrays(tree) -> list:
    # the array leaves of a model, or of its `jax.eval_shape` (ShapeDtypeStruct leaves)
    is_arr = lambda x: eqx.is_array(x) or isinstance(x, jax.ShapeDtypeStruct)
    return jax.tree_util.tree_leaves(eqx.filter(tree, is_arr))


def _members(model, kind: ModelKind, config: dict) -> int | None:
    """None for one model, K for K stacked ones; TypeError for anything else."""
    like = jax.eval_shape(lambda: kind.template(config))
    got = [np.shape(x) for x in _arrays(model)]
    want = [x.shape for x in _arrays(like)]
    if len(got) != len(want):
        raise TypeError(f"`model` does not have the structure of a {kind.cls.__name__}.")
    if got == want:
        return None
    pairs = zip(got, want, strict=True)
    k = {g[0] if len(g) == len(w) + 1 and g[1:] == w else None for g, w in pairs}
    if len(k) != 1 or None in k:
        raise TypeError(
            f"`model`: its arrays have shapes {got}, neither those of one {kind.cls.__name__} "
            f"({want}) nor of K stacked ones; save one member (`EnsembleResult.member(k)."
            "model`) or a stack from `init_ensemble`/`fit_ensemble`."
        )
    return k.pop()


def save_model(path, model) -> None:
    """Write a model (weights, configuration, scaling) to `path` atomically.

    **Arguments:**

    - `path`: file path (str, bytes or os.PathLike; its folder must exist).
    - `model`: a `DRN`, an ensemble of K stacked DRNs (`init_ensemble`,
        `EnsembleResult.models`; loaded back as the same stack), or a model of a registered kind.

    **Returns:**

    None. In a multi-process run only process 0 writes.
    """
    kind = _kind_of(model)
    config = kind.config(model)
    members = _members(model, kind, config)
    header = {"kind": "model", "model_kind": kind.name, "model": config}
    if members is not None:
        header["members"] = members
    _atomic_write(path, _pack(header, {"model": _serialise(model)}))


def _nbytes(like) -> int:
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in _arrays(like))


def _build(path: str, header: dict, section: bytes):
    """The template for the model section: kind, validated configuration, size checked first."""
    name = header.get("model_kind", "drn")  # 0.1 files: DRNs
    if name not in _KINDS:
        known = ", ".join(repr(k) for k in _KINDS)
        raise ValueError(f"{path!r}: unknown model kind {name!r} (registered: {known}).")
    kind = _KINDS[name]
    members = header.get("members")
    if members is not None and (not _is_int(members) or members < 1):
        raise ValueError(f"{path!r}: 'members' must be an integer >= 1; got {members!r}.")
    if "model" not in header:
        raise ValueError(f"{path!r}: the header has no model configuration.")
    try:
        config = kind.check(header["model"])
        shapes = jax.eval_shape(lambda: kind.template(config))  # allocates nothing
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path!r}: invalid model configuration ({err}).") from err
    need = _nbytes(shapes) * (members or 1)
    if need > len(section):
        raise ValueError(
            f"{path!r}: the header's configuration needs {need} bytes of weights but the file "
            f"holds {len(section)}; the header does not describe this file."
        )
    stored = config.get("dtype") if isinstance(config, dict) else None
    if stored is not None and jnp.dtype(stored).itemsize > jnp.dtype(jnp.float32).itemsize:
        if not jax.config.jax_enable_x64:
            warnings.warn(
                f"{path!r} holds a {stored} model but JAX's x64 mode is off, so it is loaded "
                "as float32 (precision is lost). Enable x64 before loading "
                "(jax.config.update('jax_enable_x64', True)) to keep it.",
                stacklevel=3,
            )
    if members is None:
        return kind.template(config)
    return eqx.filter_vmap(lambda _: kind.template(config))(jnp.arange(members))


def load_model(path):
    """Read a model written by `save_model` (or the best model of a training checkpoint).

    **Arguments:**

    - `path`: file path (str, bytes or os.PathLike).

    **Returns:**

    The model: a `DRN`, a stack of K DRNs if an ensemble was saved, or a model of a registered
    kind. Raises FileNotFoundError for a missing file and ValueError for a foreign, truncated,
    corrupt, edited or mismatched one.
    """
    header, sections = _unpack(path)
    shown = os.fsdecode(os.fspath(path))
    if header.get("kind") not in ("model", "checkpoint") or "model" not in sections:
        kind = header.get("kind")
        raise ValueError(f"{shown!r} holds no jaxdrn model (kind {kind!r}).")
    if header["kind"] == "model":
        known = {"kind", "model_kind", "model", "members", "sections", "jaxdrn_version",
                 "format", _DIGEST}  # fmt: skip
        extra = sorted(set(header) - known)
        if extra:
            raise ValueError(f"{shown!r}: unknown header fields {extra}.")
    like = _build(shown, header, sections["model"])
    return _deserialise(shown, sections["model"], like, "model")


# --------------------------------------------------------------------------------------------------
# training checkpoints
def check_writable(path, *, name: str = "checkpoint") -> None:
    """Probe, before any training, that a checkpoint can be written at `path`.

    Creates and removes a temporary file in the target's folder (as the atomic write will), and
    checks an existing target is a file; so a read-only folder or a bad name fails at once with
    an error naming `name` instead of after the first chunk of training. Only process 0 probes in a
    multi-process run (the only writer).

    **Arguments:**

    - `path`: the checkpoint path.
    - `name`: the argument's name for the messages.

    **Returns:**

    None; raises TypeError, FileNotFoundError, IsADirectoryError or PermissionError.
    """
    if isinstance(path, (str, bytes)) and not os.fsdecode(path):
        raise FileNotFoundError(f"`{name}`: the path is empty; give a file name.")
    try:
        path = _fspath(path)
    except (TypeError, IsADirectoryError) as err:
        raise type(err)(str(err).replace("`path`", f"`{name}`")) from None
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"`{name}`: folder {folder!r} does not exist.")
    if not _writes_here():
        return
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".jaxdrn", dir=folder)
    except OSError as err:
        raise PermissionError(
            f"`{name}`: cannot write in folder {folder!r} ({err.strerror}); checked before "
            "training so that no training is lost."
        ) from err
    os.close(fd)
    os.unlink(tmp)


def data_fingerprint(*trees) -> str:
    """A SHA-256 over the shapes, dtypes and values of every array leaf of `trees`.

    Stored in checkpoints so that resuming with other training or validation data is refused:
    the history and the best-model choice would otherwise compare losses across datasets.

    **Arguments:**

    - `trees`: the (prepared) training data, validation data, ... (PyTrees; `None` allowed).

    **Returns:**

    The hex digest.
    """
    h = hashlib.sha256()
    for i, tree in enumerate(trees):
        h.update(f"tree {i}\n".encode())
        for leaf in jax.tree_util.tree_leaves(tree):
            a = np.asarray(leaf)
            h.update(f"{a.dtype.str} {a.shape}\n".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def write_checkpoint(
    path, state, times: list, options: dict, fingerprint: dict, model=None, *, data=None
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
    - `data`: the `data_fingerprint` of the training and validation data, or None.

    **Returns:**

    None. In a multi-process run only process 0 writes.
    """
    header = {
        "kind": "checkpoint",
        "problem": fingerprint,
        "options": options,
        "shape": list(state.x.shape),
        "history_length": int(state.loss.shape[-1]),
        "times": list(times),
    }
    sections = {"state": _serialise(state)}
    if data is not None:
        header["data"] = data
    if model is not None:
        header["model"] = model[0]
        try:  # registered kinds (e.g. a hybrid) load back through their own template
            header["model_kind"] = _kind_of(model[1]).name
        except TypeError:
            pass
        sections = {"model": _serialise(model[1]), **sections}
    _atomic_write(path, _pack(header, sections))


def read_checkpoint(
    path, like_state, options: dict, fingerprint: dict, *, data=None, check_data: bool = True
):
    """Read a checkpoint for resuming, checking it was written for this problem and settings.

    **Arguments:**

    - `path`: file path.
    - `like_state`: a `TrainState` of the expected structure (the fresh initial state).
    - `options`: the settings of the resumed run (as for `write_checkpoint`).
    - `fingerprint`: the problem's `fingerprint()`.
    - `data`: the `data_fingerprint` of the resumed run's data, or None (not compared).
    - `check_data`: refuse a checkpoint written for other data (False: allow it deliberately).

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
    stored_data = header.get("data")
    if check_data and data is not None and stored_data is not None and stored_data != data:
        raise ValueError(
            f"`resume`: {os.fspath(path)!r} was written for other training or validation data "
            f"(fingerprint {stored_data[:12]}..., now {data[:12]}...): resuming would mix two "
            "datasets in one history and in the choice of the best model. Pass the same data, "
            "or `Checkpoint(..., check_data=False)` to continue on this data deliberately."
        )
    stored = header.get("options", {})
    if stored != options:
        keys = sorted(set(stored) | set(options))
        diff = {k: (stored.get(k), options.get(k)) for k in keys if stored.get(k) != options.get(k)}
        raise ValueError(f"`resume`: checkpoint options differ (stored, given): {diff}.")
    if header["shape"] != list(like_state.x.shape):
        raise ValueError(f"`resume`: checkpoint holds state of shape {header['shape']}.")
    length = header.get("history_length")
    if _is_int(length) and 0 < length <= 2**31:  # buffers grown during a long run
        from ._loop import grow_history

        like_state = grow_history(like_state, length)
    return _deserialise(path, sections["state"], like_state, "state"), list(header["times"])
