"""`jaxdrn.identify` with its defaults on synthetic measured logs: accuracy against the best linear
model, and wall time against record length.

Data: the simulated two-link robot (``jaxdrn.make_dataset``: P servo (kd = 0), APRBS commands,
the default M_u), both joints (a 2-input, 2-output system), angle sensor noise 0.005 rad,
every record cut to start in mid-motion (``examples/identify_measured.py``'s generator). A
separate test record (another seed of the signal) is scored in free run from its initial
window; it decides nothing.

For each training length Q the run records the wall time and the process CPU time of
``identify(train, validation=test)`` with default settings (float64), the chosen candidate, the
DRN's free-run FIT% per output on the test record and, where ``jaxdrn.choose_arx`` exists, the best
ARX model's (orders chosen on the same hold-out part). The load average is recorded too: on a
shared machine the wall time says little, the CPU time more.

Run: ``python benchmarks/identify.py [--quick] [--sizes 2000,100000] [--options JSON]``; writes
``results/identify.json``. ``--options '{"linear_init": 0}'``: keyword arguments of `identify`
that override its defaults (to compare settings).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import _common as C
import jax

jax.config.update("jax_enable_x64", True)

import jaxdrn  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _generator():
    spec = importlib.util.spec_from_file_location(
        "identify_measured", ROOT / "examples" / "identify_measured.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.write_synthetic_logs


def run_one(q: int, n_test: int, options: dict) -> dict:
    """Identify on a Q-sample synthetic log; time it and score it on the test record."""
    write = _generator()
    with tempfile.TemporaryDirectory() as tmp:
        train_csv, test_csv = write(tmp, n_train=q, n_test=n_test, seed=1)
        kw = dict(input="p1,p2", output="theta1,theta2", time="t")
        train, test = jaxdrn.read_csv(train_csv, **kw), jaxdrn.read_csv(test_csv, **kw)
    res, timed = timed_identify(train, test, options)
    return {
        "samples": q,
        "test_samples": n_test,
        **timed,
        "candidates": res.candidates,
        "drn_test_one_step_fit": res.metrics["validation"]["one_step"]["fit"],
    }


def timed_identify(train, test, options: dict):
    """`identify(train, validation=test, **options)`, timed (wall and process CPU) and scored.

    **Returns:** (the `Identification`, a dict of the wall and CPU seconds, the load average
    before and after, the stages, the chosen candidate, the DRN's and the best ARX's test-record
    free-run FIT (and RMSE) and the settings without the scalings).
    """
    load0 = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    res = jaxdrn.identify(train, validation=test, progress=True, **options)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    val = res.metrics["validation"]["free_run"]
    out = {
        "wall_s": wall,
        "cpu_s": cpu,
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "stages": res.stages,
        "chosen": res.candidates[res.chosen],
        "drn_test_fit": val["fit"],
        "drn_test_rmse": val["rmse"],
        "settings": {k: v for k, v in res.settings.items() if "scaling" not in k},
    }
    base = res.metrics.get("linear_baseline")
    if base is not None:
        out["arx_orders"] = base["orders"]
        out["arx_test_fit"] = base["free_run"]["fit"]
        out["arx_test_rmse"] = base["free_run"]["rmse"]
    return res, out


def run_cells(r: dict) -> str:
    """The wall, CPU, load and chosen-candidate cells of a run's Markdown row."""
    c = r["chosen"]
    return (
        f"{r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['loadavg_start'][0]:.1f} | "
        f"{c['hidden']}, {c['input_delays']}/{c['feedback_delays']}"
    )


def headline(result: dict) -> list[dict]:
    """Headline row: `identify` on the largest record measured, against 10 minutes."""
    runs = [r for r in result["runs"] if r["samples"] >= 100_000]
    if not runs:
        return []
    r = max(runs, key=lambda r: r["samples"])
    fit = ", ".join(f"{v:.1f}" for v in r["drn_test_fit"])
    arx = ", ".join(f"{v:.1f}" for v in r["arx_test_fit"])
    return [
        {
            "target": f"`identify` on {r['samples']:,} samples (defaults): ≤ 10 min on 2 cores",
            "measured": f"{r['wall_s']:.0f} s wall, {r['cpu_s']:.0f} s CPU (load "
            f"{r['loadavg_start'][0]:.1f}); test FIT {fit} % (ARX {arx} %)",
            "verdict": r["wall_s"] <= 600,
        }
    ]


def markdown(result: dict) -> str:
    """The RESULTS.md section."""
    lines = [
        "| samples | wall s | CPU s | load avg | chosen (hidden, delays) | DRN test FIT % "
        "| ARX test FIT % |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        fit = ", ".join(f"{v:.1f}" for v in r["drn_test_fit"])
        arx = ", ".join(f"{v:.1f}" for v in r.get("arx_test_fit", [])) or "n/a"
        lines.append(f"| {r['samples']} | {run_cells(r)} | {fit} | {arx} |")
    return "\n".join(lines)


def main(argv=None):
    """Run the benchmark."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argparse.ArgumentParser(add_help=False)
    extra.add_argument("--sizes", default=None)
    extra.add_argument("--options", default=None, help="JSON dict of identify() overrides")
    known, rest = extra.parse_known_args(argv)
    args = C.parse_args(__doc__.splitlines()[0], rest)
    if known.sizes:
        sizes = [int(s) for s in known.sizes.split(",")]
    else:
        sizes = [600] if args.quick else [2000, 100_000]
    options = dict(hidden=(3,), orders=((2, 2),), ensemble=2, epochs=10) if args.quick else {}
    options.update(json.loads(known.options) if known.options else {})
    runs = []
    for q in sizes:
        runs.append(run_one(q, 300 if args.quick else 2000, options))
        print(markdown({"runs": runs[-1:]}), flush=True)
    C.write_json("identify", {"quick": args.quick, "runs": runs}, args.out)


if __name__ == "__main__":
    main()
