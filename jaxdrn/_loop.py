"""The engine's host side: the chunk-by-chunk loop with progress reports and checkpoints.

`drive` calls a compiled chunk runner until every member is done; between chunks (never inside
compiled code) it spreads the wall time over the epochs, reports progress (a printed line or a
user callable) and writes checkpoints atomically. The helpers here check the options that only the
host uses (`progress`, `checkpoint`, `chunk`) and read the per-epoch history back.
"""

import sys
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from ._options import Checkpoint, check_count, check_option
from ._plan import Plan
from ._problem import AbstractProblem


def spread_times(times: list, n_recorded: int, t_start: float, t_now: float) -> None:
    """Append cumulative wall times for the epochs recorded since the last chunk."""
    new = n_recorded - len(times)
    for i in range(new):
        times.append(t_start + (t_now - t_start) * (i + 1) / new)


def grow_history(state, need: int):
    """`state` with history buffers (last axis) of at least `need` entries (NaN-padded)."""
    length = state.loss.shape[-1]
    if need <= length:
        return state
    new = max(16, 1 << (int(need) - 1).bit_length())
    pad = lambda a: jnp.concatenate(
        [a, jnp.full(a.shape[:-1] + (new - length,), jnp.nan, a.dtype)], -1
    )
    return eqx.tree_at(
        lambda s: (s.loss, s.val_loss, s.mu_hist), state,
        (pad(state.loss), pad(state.val_loss), pad(state.mu_hist)),
    )  # fmt: skip


def drive(
    run, state, *, n_recorded, chunk, times, progress, summary, save=None, every=None, epochs=None
):
    """The host loop: run chunks until done, reporting progress and writing checkpoints between.

    **Arguments:**

    - `run`: state, n -> state (the compiled chunk runner with problem and data bound).
    - `state`: the starting state.
    - `n_recorded`: state -> number of history entries recorded (max over members).
    - `chunk`: epochs per compiled call.
    - `times`: list of cumulative times, extended in place.
    - `progress`: False, True (print each chunk's summary line to stderr) or a callable receiving
        each chunk's summary dict.
    - `summary`: (state, seconds) -> summary dict with a "text" entry.
    - `save`: optional callable(state, times) writing a checkpoint, every `every` epochs and at
        the end. A failed write (full disk, permissions) warns and training goes on, so the
        result is never lost to it.
    - `epochs`: the epoch limit (sizes the history buffers; see `grow_history`).

    **Returns:**

    The final state.
    """
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    last_saved = n_recorded(state)
    while not np.all(np.asarray(state.done)):
        t_start = times[-1] if times else 0.0
        reach = int(np.max(np.asarray(state.epoch))) + chunk
        # Epoch `epochs` only records the final loss and stops (as trainlm does). Where this
        # chunk would end just before it, it joins this call rather than costing a call of its
        # own (a dispatch and a state copy); with checkpoints the chunks stay as they are, so
        # one is written at every `every` epochs.
        n = chunk + 1 if save is None and epochs is not None and reach == epochs else chunk
        state = grow_history(state, (reach if epochs is None else min(reach, epochs)) + 1)
        state = run(state, np.int32(n))  # a host scalar: no compiled conversion
        jax.block_until_ready(state)
        spread_times(times, n_recorded(state), t_start, time.perf_counter() - t0)
        if progress is True:
            print(summary(state, times[-1])["text"], file=sys.stderr, flush=True)
        elif progress:
            progress(summary(state, times[-1]))
        if save is not None:
            rec = n_recorded(state)
            if rec - last_saved >= every or np.all(np.asarray(state.done)):
                try:
                    save(state, times)
                except OSError as err:  # the trained state matters more than this file
                    warnings.warn(
                        f"`checkpoint`: writing the checkpoint failed ({err}); training goes on "
                        "and its result is returned, but the checkpoint is not up to date.",
                        stacklevel=3,
                    )
                last_saved = rec
    return state


def check_progress(progress) -> None:
    """Raise TypeError unless `progress` is a bool or a callable."""
    if not isinstance(progress, bool) and not callable(progress):
        raise TypeError(f"`progress` must be True, False or a callable; got {progress!r}.")


def prepare_checkpoint(checkpoint: Checkpoint | None, chunk):
    """Check the checkpoint option and the chunk size; fail now, not after the first chunk.

    **Returns:**

    (path to write or None, epochs between checkpoints, resume path or None, epochs per chunk).
    """
    check_option("checkpoint", checkpoint, Checkpoint)
    path = None if checkpoint is None else checkpoint.path
    if path is not None:  # fail now, not after the first chunk of training
        _io.check_writable(path, name="checkpoint")
    chunk = check_count("chunk", chunk) if chunk is not None else None
    every = 10 if checkpoint is None else checkpoint.every
    resume = None if checkpoint is None else checkpoint.resume_path()
    return path, every, resume, chunk or (every if path is not None else 20)


def history_of(state, plan: Plan, times: list) -> dict:
    """Per-epoch history lists from the state's buffers (host side, one member)."""
    n = int(state.epoch) + int(bool(state.done))
    hist = {"loss": np.asarray(state.loss)[:n].tolist(), "time": list(times[:n])}
    if plan.has_val:
        hist["val_loss"] = np.asarray(state.val_loss)[:n].tolist()
    if plan.kind == "lm":
        hist["mu"] = np.asarray(state.mu_hist)[:n].tolist()
    return hist


def checkpoint_saver(path, problem: AbstractProblem, opts: dict, full=lambda s: s, data=None):
    """A callable(state, times) writing `problem`'s checkpoint to `path` (None: no saving).

    `full` maps the state as it lies in the loop to the one written (e.g. unpadded members);
    `data` is the data fingerprint stored with it (see `data_check`).
    """
    if path is None:
        return None

    def save(state, times):
        state = full(state)
        best = state.best_x
        best = best if best.ndim == 1 else best[int(np.argmin(np.asarray(state.best_val)))]
        model = problem.checkpoint_model(best)
        _io.write_checkpoint(path, state, times, opts, problem.fingerprint(), model, data=data)

    return save


def data_check(checkpoint, data, validation) -> tuple[str | None, bool]:
    """(fingerprint of the training and validation data, whether a resume must match it).

    Computed only when a checkpoint is written or read: resuming on other data would mix two
    datasets in one history and compare their losses in the choice of the best model.
    """
    if checkpoint is None or (checkpoint.path is None and checkpoint.resume_path() is None):
        return None, False
    return _io.data_fingerprint(data, validation), bool(checkpoint.check_data)
