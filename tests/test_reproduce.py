"""The main job (examples/reproduce_paper.py) end to end in its --quick form."""

import importlib.util
import json
import math
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "reproduce_paper.py"


def _load():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quick_run_writes_finite_outputs(tmp_path):
    results = _load().main(["--quick", "--out", str(tmp_path)])
    outputs = ("fig4_drn1.png", "fig5_drn2.png", "metrics.json", "tables.md", "results.md")
    for name in outputs + ("drn1.eqx", "drn2.eqx"):
        assert (tmp_path / name).stat().st_size > 0, name
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written.keys() == results.keys()
    for net in ("drn1", "drn2"):
        for record in ("train", "validation"):
            entry = written[net][record]
            for k in ("fit", "nrmse", "rmse"):
                assert math.isfinite(entry[k]), (net, record, k)
            assert entry["fit"] == pytest.approx(100 * (1 - entry["nrmse"]))
    assert written["settings"]["n_train"] == 300 and written["settings"]["quick"]
    assert written["environment"]["jax"]
    tables = (tmp_path / "tables.md").read_text()
    assert tables.count("| 10 |") == 2  # ten hidden neurons in each of the two tables


def test_bad_option_is_named(capsys):
    with pytest.raises(SystemExit):
        _load().parse_args(["--members", "0"])
    assert "--members" in capsys.readouterr().err
