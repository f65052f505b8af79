"""`jaxdrn.identify` with its defaults on synthetic stand-ins of three public nonlinear benchmarks,
against the best ARX model.

These are NOT the benchmark data sets: they are systems written here, of the same kind, so that the
defaults are tried on electronics, fluids and a block-oriented system the library was never tuned
on. Each has a training record and a separate test record (another seed of the same input class,
scored in free run from its own initial window; it decides nothing).

- ``silverbox``: an electronic Duffing oscillator, x'' + 2 zeta w0 x' + w0^2 (x + a x^3) = w0^2 u,
  w0 = 2 pi 60 Hz, zeta = 0.05, sampled at 610.35 Hz (RK4, 8 substeps); input band-limited noise
  (to 200 Hz); output x with 1 % sensor noise. 10,000 training samples.
- ``tanks``: cascaded water tanks with overflow, x1' = -k1 sqrt(x1) + k4 u, x2' = k1 sqrt(x1)
  - k3 sqrt(x2) (what leaves the upper tank enters the lower one), both levels saturating at 10
  (the upper tank's overflow partly falls into the lower one), sampled every 4 s; input a
  low-frequency multisine in [0, 10]; output x2 with noise. 1,024 training samples, as the real
  benchmark.
- ``wiener_hammerstein``: a 3rd-order Chebyshev low-pass, a saturating diode-like static
  nonlinearity, a 3rd-order inverse-Chebyshev filter; input filtered Gaussian noise; output noise.
  20,000 training samples.

For each: ``identify(train, validation=test)`` with default settings (float64), its wall and CPU
time, the chosen candidate, the DRN's free-run FIT % and RMSE on the test record, and the best ARX
model's (orders chosen on the same hold-out part, ``metrics["linear_baseline"]``).

Run: ``python benchmarks/systems.py [--quick] [--only silverbox,tanks,wiener_hammerstein]
[--options JSON] [--out PATH]``; writes ``results/systems.json`` (or PATH).
``--quick``: short records and a one-candidate grid. ``--options '{"training": "closed"}'``:
keyword arguments of `identify` that override its defaults (to compare settings).
``--tanks-csv PATH``: also run on the REAL Cascaded Tanks records, from the benchmark's own file
``dataBenchmark.csv`` (not in this repository; train on the estimation record, score on the test
record, as the benchmark defines); ``--only none`` runs only that. ``--robot-arm-csv PATH``: also
run on the REAL DaISy flexible robot arm record (1,024 samples of torque u and arm acceleration y,
not in this repository; columns u, y; no split is defined, so the first 75 % trains and the last
25 % tests). ``--exchanger-csv PATH``: also run on the REAL DaISy liquid-saturated steam heat
exchanger record (columns ts, q = liquid flow rate, th = outlet temperature; sampled every
second; first 75 % trains, last 25 % tests). ``--buck-csv PATH``: also run on a measured DC-DC
buck converter record (SysIdentPy's ``buck_id.csv`` with ``buck_valid.csv`` beside it, reduced
to columns u, y; 10 us sampling; not in this repository): train on the identification file, test
on the validation file, as its authors split it. ``--heating-csv PATH``: also run on the REAL
DaISy heating system record (801 samples every 2 s, heater voltage u and temperature y as
columns u, y; first 75 % trains, last 25 % tests).

Any other measured record runs without code: ``--csv PATH --input COL[,COL] --output COL[,COL]
(--dt S | --time COL) [--split F] [--name NAME]`` reads one CSV file (columns by name or
zero-based index, as `jaxdrn.read_csv` takes them), trains on its first F (default 0.75) and
tests on the rest, and names the run NAME (default the file's stem). Example:
``--only none --csv dryer.csv --input u --output y --dt 0.08``.
"""

from __future__ import annotations

import argparse
import json
import sys

import _common as C
import jax
import numpy as np
from scipy import signal

jax.config.update("jax_enable_x64", True)

from identify import run_cells, timed_identify  # noqa: E402

import jaxdrn  # noqa: E402


def _band_noise(rng, n, cutoff, order=4):
    """Gaussian noise low-passed at `cutoff` (a fraction of Nyquist), unit RMS."""
    b, a = signal.butter(order, cutoff)
    e = signal.lfilter(b, a, rng.normal(size=n + 200))[200:]
    return e / np.std(e)


def silverbox(n, seed, *, noise=0.01):
    """The Duffing oscillator (see the module doc): an `IOData` of n samples."""
    rng = np.random.default_rng(seed)
    fs, sub = 610.35, 8
    w0, zeta, a3 = 2 * np.pi * 60.0, 0.05, 1.0
    u = 0.5 * _band_noise(rng, n, 200.0 / (fs / 2))
    h = 1.0 / fs / sub

    def f(s, ut):
        x, v = s
        return np.array([v, w0**2 * (ut - x - a3 * x**3) - 2 * zeta * w0 * v])

    s, y = np.zeros(2), np.empty(n)
    for t in range(n):
        for _ in range(sub):  # zero-order hold on the input
            k1 = f(s, u[t])
            k2 = f(s + 0.5 * h * k1, u[t])
            k3 = f(s + 0.5 * h * k2, u[t])
            k4 = f(s + h * k3, u[t])
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        y[t] = s[0]
    y = y + noise * np.std(y) * rng.normal(size=n)
    return jaxdrn.IOData(u, y, 1.0 / fs, input_names=["V1"], output_names=["V2"])


def tanks(n, seed, *, noise=0.05):
    """The cascaded tanks with overflow (see the module doc): an `IOData` of n samples."""
    rng = np.random.default_rng(seed)
    dt, sub = 4.0, 40
    k1, k3, k4, top, spill = 0.05, 0.05, 0.022, 10.0, 0.5
    t = np.arange(n) * dt
    freqs = np.arange(1, 30) / (n * dt)  # a multisine to ~0.0072 Hz (the real one ~0.0144)
    phases = rng.uniform(0, 2 * np.pi, freqs.size)
    ms = np.sin(2 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(0)
    u = np.clip(5.0 + 4.0 * ms / np.max(np.abs(ms)), 0.0, 10.0)
    h = dt / sub
    x1, x2, y = 2.0, 2.0, np.empty(n)
    for i in range(n):
        for _ in range(sub):  # explicit Euler with a fine step; levels stay in [0, top]
            q1 = k1 * np.sqrt(max(x1, 0.0))
            x1_new = x1 + h * (k4 * u[i] - q1)
            over = max(x1_new - top, 0.0)
            x1 = min(max(x1_new, 0.0), top)
            x2 = x2 + h * (q1 - k3 * np.sqrt(max(x2, 0.0))) + spill * over
            x2 = min(max(x2, 0.0), top)
        y[i] = x2
    y = y + noise * rng.normal(size=n)
    return jaxdrn.IOData(u, y, dt, input_names=["u"], output_names=["x2"])


def wiener_hammerstein(n, seed, *, noise=0.01):
    """Filter - saturating nonlinearity - filter (see the module doc): an `IOData` of n samples."""
    rng = np.random.default_rng(seed)
    u = 0.8 * _band_noise(rng, n, 0.4, order=6)
    b1, a1 = signal.cheby1(3, 0.5, 0.3)
    b2, a2 = signal.cheby2(3, 40, 0.5)
    x = signal.lfilter(b1, a1, u)
    z = np.where(x > 0, np.tanh(2.0 * x) / 2.0, 0.1 * x)  # a diode-like saturating branch
    y = signal.lfilter(b2, a2, z)
    y = y + noise * np.std(y) * rng.normal(size=n)
    return jaxdrn.IOData(u, y, 1.0 / 51200.0, input_names=["u"], output_names=["y"])


SYSTEMS = {
    "silverbox": (silverbox, 10_000, 5_000),
    "tanks": (tanks, 1_024, 1_024),
    "wiener_hammerstein": (wiener_hammerstein, 20_000, 5_000),
}


def cascaded_tanks_csv(path) -> tuple:
    """The real Cascaded Tanks records from the benchmark's own file (``dataBenchmark.csv``:
    columns uEst, uVal, yEst, yVal, Ts = 4 s): `(train, test)` = the estimation and the test
    record, as the benchmark splits them."""
    read = lambda u, y: jaxdrn.read_csv(path, input=u, output=y, dt=4.0)
    return read("uEst", "yEst"), read("uVal", "yVal")


def robot_arm_csv(path) -> tuple:
    """The real DaISy flexible robot arm record (columns u, y; 1,024 samples, sample time not
    given, taken as 1): `(train, test)` = its first 75 % and its last 25 %."""
    return jaxdrn.read_csv(path, input="u", output="y", dt=1.0).split(0.75)


def exchanger_csv(path) -> tuple:
    """The real DaISy heat exchanger record (columns ts, q, th; 1 s): `(train, test)` = its first
    75 % and its last 25 %."""
    return jaxdrn.read_csv(path, input="q", output="th", time="ts").split(0.75)


def buck_csv(path, valid_path=None) -> tuple:
    """A measured DC-DC buck converter record (SysIdentPy's ``buck_id.csv`` and ``buck_valid.csv``,
    columns u = input, y = output voltage, sampled every 10 us; reduced here to the columns u, y):
    `(train, test)` = the identification file and the validation file, as they are split.
    `valid_path` defaults to ``buck_valid.csv`` beside `path`."""
    from pathlib import Path

    valid_path = valid_path or Path(path).with_name("buck_valid.csv")
    read = lambda p: jaxdrn.read_csv(p, input="u", output="y", dt=1e-5)
    return read(path), read(valid_path)


def heating_csv(path) -> tuple:
    """The real DaISy heating system record (heater drive voltage u, temperature y; 801 samples
    every 2 s, columns u, y): `(train, test)` = its first 75 % and its last 25 %."""
    return jaxdrn.read_csv(path, input="u", output="y", dt=2.0).split(0.75)


def csv_record(path, *, input, output, dt=None, time=None, split=0.75) -> tuple:
    """Any measured record in one CSV file: `(train, test)` = its first `split` and the rest."""
    if not 0.0 < split < 1.0:
        raise SystemExit(f"systems.py: --split must be in (0, 1); got {split}.")
    if (dt is None) == (time is None):
        raise SystemExit("systems.py: --csv needs exactly one of --dt S and --time COL.")
    return jaxdrn.read_csv(path, input=input, output=output, dt=dt, time=time).split(split)


def run_one(name: str, quick: bool, overrides: dict | None = None, records=None) -> dict:
    """Identify one system with the defaults (or `overrides` of them) and score it on its test
    record; `records` = (train, test) in place of the simulated ones."""
    if records is None:
        make, n_train, n_test = SYSTEMS[name]
        if quick:
            n_train, n_test = min(n_train, 600), min(n_test, 300)
        train, test = make(n_train, seed=1), make(n_test, seed=2)
    else:
        train, test = records
        n_train, n_test = train.n_samples, test.n_samples
    options = dict(hidden=(3,), orders=((2, 2),), ensemble=2, epochs=10) if quick else {}
    options.update(overrides or {})
    res, timed = timed_identify(train, test, options)
    return {
        "system": name,
        "train_samples": n_train,
        "test_samples": n_test,
        **timed,
        "overrides": overrides or {},
        "holdout_fit": res.metrics["holdout"]["free_run"]["fit"],
        "train_fit": res.metrics["train"]["free_run"]["fit"],
    }


def markdown(result: dict) -> str:
    """The RESULTS.md section."""
    lines = [
        "Synthetic stand-ins written in `benchmarks/systems.py`, not the public data sets; "
        "free run on a separate test record.",
        "",
        "| system | train samples | wall s | CPU s | load avg | chosen (hidden, delays) "
        "| DRN FIT % | DRN RMSE | ARX (na, nb, nk) | ARX FIT % | ARX RMSE |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        fmt = lambda vals, f: ", ".join(format(v, f) for v in vals) or "n/a"
        lines.append(
            f"| {r['system']} | {r['train_samples']} | {run_cells(r)} | "
            f"{fmt(r['drn_test_fit'], '.1f')} | {fmt(r['drn_test_rmse'], '.4g')} | "
            f"{r.get('arx_orders', 'n/a')} | {fmt(r.get('arx_test_fit', []), '.1f')} | "
            f"{fmt(r.get('arx_test_rmse', []), '.4g')} |"
        )
    return "\n".join(lines)


def main(argv=None):
    """Run the benchmark."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argparse.ArgumentParser(add_help=False, allow_abbrev=False)  # --out is not --output
    extra.add_argument("--only", default=None)
    extra.add_argument("--options", default=None, help="JSON dict of identify() overrides")
    extra.add_argument(
        "--tanks-csv", default=None, help="the real Cascaded Tanks file (dataBenchmark.csv)"
    )
    extra.add_argument(
        "--robot-arm-csv", default=None, help="the real DaISy robot arm file (columns u, y)"
    )
    extra.add_argument(
        "--exchanger-csv", default=None, help="the real DaISy heat exchanger file (ts, q, th)"
    )
    extra.add_argument(
        "--buck-csv", default=None, help="a buck converter file (u, y), buck_valid.csv beside it"
    )
    extra.add_argument(
        "--heating-csv", default=None, help="the real DaISy heating system file (columns u, y)"
    )
    extra.add_argument("--csv", default=None, help="any measured record (see --input, --output)")
    extra.add_argument("--input", default=None, help="--csv: input column(s), comma-separated")
    extra.add_argument("--output", default=None, help="--csv: output column(s), comma-separated")
    extra.add_argument("--dt", type=float, default=None, help="--csv: sample time in seconds")
    extra.add_argument("--time", default=None, help="--csv: the time column (instead of --dt)")
    extra.add_argument("--split", type=float, default=0.75, help="--csv: training share")
    extra.add_argument("--name", default=None, help="--csv: the run's name (default: file stem)")
    known, rest = extra.parse_known_args(argv)
    args = C.parse_args(__doc__.splitlines()[0], rest)
    names = known.only.split(",") if known.only else list(SYSTEMS)
    if known.only == "none":
        names = []
    for n in names:
        if n not in SYSTEMS:
            raise SystemExit(f"systems.py: unknown system {n!r}; choose from {list(SYSTEMS)}")
    overrides = json.loads(known.options) if known.options else None
    jobs = [(name, None) for name in names]
    if known.tanks_csv:
        jobs.append(("cascaded_tanks_real", cascaded_tanks_csv(known.tanks_csv)))
    if known.robot_arm_csv:
        jobs.append(("robot_arm_real", robot_arm_csv(known.robot_arm_csv)))
    if known.exchanger_csv:
        jobs.append(("exchanger_real", exchanger_csv(known.exchanger_csv)))
    if known.buck_csv:
        jobs.append(("buck_real", buck_csv(known.buck_csv)))
    if known.heating_csv:
        jobs.append(("heating_real", heating_csv(known.heating_csv)))
    if known.csv:
        from pathlib import Path

        if not (known.input and known.output):
            raise SystemExit("systems.py: --csv needs --input COL and --output COL.")
        records = csv_record(known.csv, input=known.input, output=known.output, dt=known.dt,
                             time=known.time, split=known.split)  # fmt: skip
        jobs.append((known.name or Path(known.csv).stem, records))
    runs = []
    for name, records in jobs:
        runs.append(run_one(name, args.quick, overrides, records))
        print(markdown({"runs": runs[-1:]}), flush=True)
    C.write_json("systems", {"quick": args.quick, "runs": runs}, args.out)


if __name__ == "__main__":
    main()
