"""Checkpoints: atomic writes, resume reaches the uninterrupted result, survives SIGKILL."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import optax
import pytest
from helpers import flat

from jaxdrn import (
    DRN,
    Checkpoint,
    Stopping,
    _io,
    fit,
    fit_ensemble,
    init_ensemble,
    load_model,
    save_model,
)

TRUE = DRN(3, key=jax.random.PRNGKey(5))
U = jax.random.uniform(jax.random.PRNGKey(2), (100,), minval=-1, maxval=1)
Y = TRUE(U) + 0.05 * jax.random.normal(jax.random.PRNGKey(9), (100,))
UV = jax.random.uniform(jax.random.PRNGKey(3), (50,), minval=-1, maxval=1)
YV = TRUE(UV)
M0 = DRN(3, key=jax.random.PRNGKey(1))


def _same(a, b):
    assert a.stop_reason == b.stop_reason and a.epochs == b.epochs
    assert a.history["loss"] == b.history["loss"]  # bit-identical
    assert all(np.array_equal(x, y) for x, y in zip(flat(a.model), flat(b.model), strict=True))


def test_resume_after_interruption(tmp_path, monkeypatch):
    path = tmp_path / "run.ckpt"
    kw = dict(epochs=40, validation=(UV, YV))
    full = fit(M0, U, Y, **kw)
    real, calls = _io.write_checkpoint, []

    def interrupting(*args, **kwargs):
        real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(_io, "write_checkpoint", interrupting)
    with pytest.raises(KeyboardInterrupt):
        fit(M0, U, Y, checkpoint=path, checkpoint_every=3, **kw)
    monkeypatch.undo()
    assert isinstance(load_model(path), DRN)  # the best model so far
    resumed = fit(M0, U, Y, resume=path, checkpoint=path, checkpoint_every=3, **kw)
    _same(resumed, full)
    assert len(resumed.history["time"]) == len(full.history["time"])
    again = fit(M0, U, Y, resume=path, **kw)  # resuming a finished run returns it
    _same(again, full)
    with pytest.raises(ValueError, match="options differ"):
        fit(M0, U, Y, resume=path, epochs=40, validation=(UV, YV), max_fail=3)
    with pytest.raises(ValueError, match="model"):
        fit(DRN(4, key=jax.random.PRNGKey(1)), U, Y, resume=path, **kw)
    save_model(tmp_path / "net", M0)
    with pytest.raises(ValueError, match="not a training checkpoint"):
        fit(M0, U, Y, resume=tmp_path / "net", **kw)


@pytest.mark.slow
def test_ensemble_checkpoint_resume(tmp_path):
    path = tmp_path / "ens.ckpt"
    models = init_ensemble(jax.random.split(jax.random.PRNGKey(0), 2), 3)
    kw = dict(optimiser=optax.adam(1e-2), stopping=Stopping(epochs=12))
    full = fit_ensemble(models, U, Y, checkpoint=Checkpoint(path, every=4), **kw)
    resumed = fit_ensemble(models, U, Y, checkpoint=Checkpoint(None, resume=path), **kw)
    np.testing.assert_array_equal(full.history["loss"], resumed.history["loss"])
    assert isinstance(load_model(path), DRN)


SCRIPT = textwrap.dedent(
    """
    import sys, time
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import optax
    import jaxdrn
    from jaxdrn import _io

    real = _io._fsync

    def slow_fsync(fd):  # widen the window in which a checkpoint is being written
        real(fd)
        with open(sys.argv[3], "a") as f:
            f.write("w\\n")
        time.sleep(0.4)

    _io._fsync = slow_fsync
    d = np.load(sys.argv[2])
    model = jaxdrn.DRN(3, key=jax.random.PRNGKey(1))
    jaxdrn.fit(model, d["u"], d["y"], optimiser=optax.sgd(1e-3), stopping=jaxdrn.Stopping(300),
               checkpoint=jaxdrn.Checkpoint(sys.argv[1], every=10))
    """
)


def test_sigkill_during_checkpoint_then_resume(tmp_path):
    ckpt, data, marker = tmp_path / "run.ckpt", tmp_path / "data.npz", tmp_path / "writes"
    np.savez(data, u=np.asarray(U), y=np.asarray(Y))
    (tmp_path / "child.py").write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen(
        [sys.executable, str(tmp_path / "child.py"), str(ckpt), str(data), str(marker)], env=env
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and child.poll() is None:
            if marker.exists() and len(marker.read_text().split()) >= 2:
                break  # the second checkpoint is being written (fsync'd, not yet renamed)
            time.sleep(0.02)
        assert child.poll() is None, "training ended before it could be killed"
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    assert isinstance(load_model(ckpt), DRN)  # the first checkpoint is intact
    kw = dict(optimiser=optax.sgd(1e-3), stopping=Stopping(300))
    resumed = fit(M0, U, Y, checkpoint=Checkpoint(ckpt, every=10, resume=True), **kw)
    _same(resumed, fit(M0, U, Y, **kw))
