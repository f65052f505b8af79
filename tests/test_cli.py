"""The `jaxdrn` console script: identify and evaluate on CSV files, in-process."""

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import jaxdrn
from jaxdrn._cli import main


def _csv(path, q, seed):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1, 1, size=q // 8 + 1), 8)[:q]
    y = np.zeros(q)
    y[0] = 0.5
    for t in range(q - 1):
        y[t + 1] = 0.7 * y[t] + 0.5 * np.tanh(2 * u[t])
    jaxdrn.write_csv(path, jaxdrn.IOData(u, y, 0.02, input_names="cmd", output_names="pos"))
    return path


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    # `main` turns JAX's persistent compilation cache on for its process; in-process here it
    # would stay on for every later test of the worker, so the switch is only recorded
    calls = []
    monkeypatch.setattr(jaxdrn._compile, "enable_compile_cache", lambda *a: calls.append(a))
    return calls


def test_compile_cache_switch(tmp_path, _no_disk_cache):
    train = _csv(tmp_path / "train.csv", 200, 0)
    argv = ["identify", str(train), "--input", "cmd", "--output", "nope", "--out", str(tmp_path)]
    with pytest.raises(SystemExit):  # a missing column: the cache was switched on before
        main(argv)
    assert _no_disk_cache == [()]
    with pytest.raises(SystemExit):
        main(argv + ["--no-compile-cache"])
    assert _no_disk_cache == [()]


def test_enable_compile_cache_keeps_programs(tmp_path):
    # in a fresh process (JAX's configuration is global): the folder is made, every compiled
    # program lands there, and a folder the process already chose is kept
    import subprocess
    import sys

    code = (
        "import jax, jaxdrn, os, sys\n"
        "p = jaxdrn.enable_compile_cache(sys.argv[1])\n"
        "assert p == sys.argv[1], p\n"
        "jax.jit(lambda x: x * 2 + 1)(jax.numpy.arange(3.0)).block_until_ready()\n"
        "assert jaxdrn.enable_compile_cache(sys.argv[1] + '-other') == p\n"
        "print(len(os.listdir(p)))\n"
    )
    folder = tmp_path / "xla"
    out = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) >= 1


def test_console_script_declared():
    root = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["jaxdrn"] == "jaxdrn._cli:main"


def test_identify_then_evaluate(tmp_path, capsys):
    train, test = _csv(tmp_path / "train.csv", 400, 0), _csv(tmp_path / "test.csv", 300, 1)
    out = tmp_path / "run"
    argv = ["identify", str(train), "--input", "cmd", "--output", "pos", "--validation",
            str(test), "--out", str(out), "--hidden", "3", "--orders", "2:2", "--ensemble", "2",
            "--epochs", "15"]  # fmt: skip
    assert main(argv) == 0
    for name in ("model.jaxdrn", "metrics.json", "report.md", "compare.png", "residuals.png"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["validation"]) == {"rmse", "nrmse", "fit"} and len(m["validation"]["fit"]) == 1
    assert m["settings"]["dt"] == pytest.approx(0.02)  # found from the "t" column
    model = jaxdrn.load_model(out / "model.jaxdrn")
    test_rec = jaxdrn.read_csv(test, input="cmd", output="pos", time="t")
    want = jaxdrn.prediction_metrics(model, test_rec)["fit"][0]
    assert m["validation"]["fit"][0] == pytest.approx(float(want), rel=1e-6)
    report = (out / "report.md").read_text()
    for part in ("## Candidates", "initial window", "## Residual analysis", "FIT",
                 "initialisation: 50% of the members from the best ARX",
                 "output bounds: the simulated outputs saturate at"):  # fmt: skip
        assert part in report, part
    # the saved model keeps identify's output bounds (training range widened by 50 % each side)
    assert model.output_bounds == tuple(tuple(b) for b in m["settings"]["output_bounds"])
    err = capsys.readouterr().err
    assert "candidate 1/1" in err  # progress on the terminal

    res = tmp_path / "eval.json"
    assert main(["evaluate", str(out / "model.jaxdrn"), str(test), "--input", "cmd", "--output",
                 "pos", "--k", "5", "--out", str(res)]) == 0  # fmt: skip
    ev = json.loads(res.read_text())
    assert set(ev["horizons"]) == {"k=1", "k=5", "free_run"}
    assert ev["horizons"]["free_run"]["fit"][0] == pytest.approx(m["validation"]["fit"][0])
    k5 = jaxdrn.prediction_metrics(model, test_rec, 5)["fit"][0]
    assert ev["horizons"]["k=5"]["fit"][0] == pytest.approx(float(k5), rel=1e-6)
    assert "5-step-ahead" in capsys.readouterr().out
    assert math.isfinite(ev["horizons"]["k=1"]["rmse"][0])


def test_cli_errors(tmp_path):
    train = _csv(tmp_path / "train.csv", 100, 0)
    with pytest.raises(SystemExit, match="linear_init"):
        main(["identify", str(train), "--input", "cmd", "--output", "pos", "--out",
              str(tmp_path), "--linear-init", "2"])  # fmt: skip
    with pytest.raises(SystemExit, match="committee"):
        main(["identify", str(train), "--input", "cmd", "--output", "pos", "--out",
              str(tmp_path), "--committee", "0"])  # fmt: skip
    with pytest.raises(SystemExit, match="no column 'nope'"):
        main(["identify", str(train), "--input", "nope", "--output", "pos", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="model"):
        main(["evaluate", str(tmp_path / "missing.jaxdrn"), str(train), "--input", "cmd",
              "--output", "pos"])  # fmt: skip
    nodt = tmp_path / "nodt.csv"
    nodt.write_text("a,b\n1,2\n3,4\n5,6\n")
    with pytest.raises(SystemExit, match="--dt"):
        main(["identify", str(nodt), "--input", "a", "--output", "b"])
    with pytest.raises(SystemExit):
        main(["evaluate", "m", str(train), "--input", "cmd", "--output", "pos", "--k", "0"])


def test_option_parsers():
    from jaxdrn._cli import parser

    args = parser().parse_args(
        ["identify", "a.csv", "--input", "u", "--output", "y", "--orders", "2:2,3:1",
         "--hidden", "4,8", "--regularisation", "bayes", "--training", "closed"]
    )  # fmt: skip
    assert args.orders == ((2, 2), (3, 1)) and args.hidden == (4, 8)
    assert args.regularisation == "bayes" and args.training == "closed"
    assert parser().parse_args(["identify", "a", "--input", "u", "--output", "y",
                                "--regularisation", "0.01"]).regularisation == 0.01  # fmt: skip
    margin = lambda *a: parser().parse_args(["identify", "a", "--input", "u", "--output", "y",
                                             *a]).output_margin  # fmt: skip
    assert margin() is None and margin("--output-margin", "0.25") == 0.25
    assert margin("--output-margin", "none") == "none"
    for bad in (
        ["--orders", "2"],
        ["--regularisation", "-1"],
        ["--training", "open"],
        ["--output-margin", "-0.5"],
        ["--output-margin", "wide"],
    ):
        with pytest.raises(SystemExit):
            parser().parse_args(["identify", "a", "--input", "u", "--output", "y", *bad])
    k = parser().parse_args(["evaluate", "m", "d", "--input", "u", "--output", "y", "--k", "inf"]).k
    assert k == math.inf
