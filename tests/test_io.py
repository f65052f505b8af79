"""save_model / load_model: round trip and clear errors for missing, foreign, truncated files."""

import json

import jax
import numpy as np
import pytest
from helpers import tree_allclose

from jaxdrn import DRN, _io, load_model, paper_drn, save_model


def test_round_trip(tmp_path):
    model = DRN(
        4, key=jax.random.PRNGKey(0), n_in=2, n_out=2, feedback_delays=(1, 3),
        input_scaling=([0.1, 0.2], [2.0, 3.0]), output_scaling=(0.5, 1.5),
    )  # fmt: skip
    path = tmp_path / "net.jaxdrn"
    save_model(path, model)
    back = load_model(path)
    assert back.feedback_delays == (1, 3) and back.input_scaling == model.input_scaling
    assert tree_allclose(back, model, rtol=0, atol=0)
    u = np.ones((5, 2))
    np.testing.assert_array_equal(back(u), model(u))
    save_model(str(path), paper_drn(1))  # overwrite atomically
    assert tree_allclose(load_model(str(path)), paper_drn(1), rtol=0, atol=0)
    header = json.loads(path.read_bytes().split(b"\n")[1])
    assert header["kind"] == "model" and header["jaxdrn_version"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_errors(tmp_path):
    path = tmp_path / "net.jaxdrn"
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_model(path)
    with pytest.raises(FileNotFoundError, match="folder"):
        save_model(tmp_path / "missing" / "x.jaxdrn", paper_drn(1))
    with pytest.raises(TypeError, match="model"):
        save_model(path, {"w": 1})
    (tmp_path / "foreign").write_bytes(b"PK\x03\x04 not a model")
    with pytest.raises(ValueError, match="not a jaxdrn file"):
        load_model(tmp_path / "foreign")
    save_model(path, paper_drn(2))
    blob = path.read_bytes()
    (tmp_path / "cut").write_bytes(blob[:-10])
    with pytest.raises(ValueError, match="truncated"):
        load_model(tmp_path / "cut")
    (tmp_path / "cuthead").write_bytes(blob[:30])
    with pytest.raises(ValueError, match="header"):
        load_model(tmp_path / "cuthead")
    flipped = bytearray(blob)
    flipped[-5] ^= 0xFF
    (tmp_path / "flip").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupt"):
        load_model(tmp_path / "flip")
    # a consistent file whose header describes another network than its payload
    header = {"kind": "model", "model": {**_io.model_config(paper_drn(1)), "hidden": 4}}
    payload = _io._serialise(paper_drn(1))
    (tmp_path / "mismatch").write_bytes(_io._pack(header, {"model": payload}))
    with pytest.raises(ValueError, match="does not match"):
        load_model(tmp_path / "mismatch")


def test_output_bounds_round_trip_and_old_files(tmp_path):
    # identify's output bounds are part of the model: saved, loaded, and simulated with
    model = DRN(3, key=jax.random.PRNGKey(1), n_out=2, output_scaling=([1.0, -1.0], [2.0, 0.5]))
    bounded = model.with_output_bounds(([-0.5, -1.2], [0.4, -0.8]))
    path = tmp_path / "bounded.jaxdrn"
    save_model(path, bounded)
    back = load_model(path)
    assert back.output_bounds == ((-0.5, -1.2), (0.4, -0.8))
    u = np.linspace(-3.0, 3.0, 40)
    np.testing.assert_array_equal(back(u), bounded(u))
    # a model without bounds is written exactly as before the field existed, so files written
    # by earlier versions (no "output_bounds" key) load, unbounded
    assert "output_bounds" not in _io.model_config(model)
    save_model(path, model)
    assert load_model(path).output_bounds is None
    header = {
        "kind": "model",
        "model": {**_io.model_config(model), "output_bounds": [[1.0], [0.0]]},
    }
    (tmp_path / "bad").write_bytes(_io._pack(header, {"model": _io._serialise(model)}))
    with pytest.raises(ValueError, match="output_bounds"):
        load_model(tmp_path / "bad")
