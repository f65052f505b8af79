"""The engine's host side: the chunk-by-chunk loop with progress reports and checkpoints.

`drive` calls a compiled chunk runner until every member is done; between chunks (never inside
compiled code) it spreads the wall time over the epochs, reports progress (a printed line or a
user callable) and writes checkpoints atomically. The helpers here check the options that only the
host uses (`progress`, `checkpoint`, `chunk`) and read the per-epoch history back.
"""

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from ._options import Checkpoint, check_option
from ._plan import Plan
from ._problem import AbstractProblem
from ._validate import check_positive_int


def spread_times(times: list, n_recorded: int, t_start: float, t_now: float) -> None:
    """Append cumulative wall times for the epochs recorded since the last chunk."""
    new = n_recorded - len(times)
    for i in range(new):
        times.append(t_start + (t_now - t_start) * (i + 1) / new)


def drive(run, state, *, n_recorded, chunk, times, progress, summary, save=None, every=None):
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
        the end.

    **Returns:**

    The final state.
    """
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    last_saved = n_recorded(state)
    n = jnp.asarray(chunk, jnp.int32)
    while not np.all(np.asarray(state.done)):
        t_start = times[-1] if times else 0.0
        state = run(state, n)
        jax.block_until_ready(state)
        spread_times(times, n_recorded(state), t_start, time.perf_counter() - t0)
        if progress is True:
            print(summary(state, times[-1])["text"], file=sys.stderr, flush=True)
        elif progress:
            progress(summary(state, times[-1]))
        if save is not None:
            rec = n_recorded(state)
            if rec - last_saved >= every or np.all(np.asarray(state.done)):
                save(state, times)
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
    if path is not None:
        folder = os.path.dirname(os.path.abspath(os.fspath(path)))
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"`checkpoint`: folder {folder!r} does not exist.")
    chunk = check_positive_int("chunk", chunk) if chunk is not None else None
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


def checkpoint_saver(path, problem: AbstractProblem, opts: dict, full=lambda s: s):
    """A callable(state, times) writing `problem`'s checkpoint to `path` (None: no saving).

    `full` maps the state as it lies in the loop to the one written (e.g. unpadded members).
    """
    if path is None:
        return None

    def save(state, times):
        state = full(state)
        best = state.best_x
        best = best if best.ndim == 1 else best[int(np.argmin(np.asarray(state.best_val)))]
        model = problem.checkpoint_model(best)
        _io.write_checkpoint(path, state, times, opts, problem.fingerprint(), model)

    return save
