"""Training cost: loss against wall time for LM (RTRL Jacobians), Adam (BPTT), Adam (RTRL) and plain
gradient descent, on the paper's identification data, several seeds; time to a validation FIT% of
95.

Data: ``jaxdrn.make_dataset()`` defaults, joint 1 (Q = 1000 training samples, a validation record
driven
by another signal); m = 10, no scaling (the paper's network), float64. Validation stopping is
relaxed
(``max_fail`` = epochs) so every curve runs its full length; the best-by-validation model is still
kept.

Each configuration is run twice with identical arguments: the first call compiles, the second is the
one timed (``history["time"]``: cumulative wall seconds per epoch). The difference of the two
totals is
the first-call overhead (tracing and compilation) of ``fit``.

FIT% = 100 (1 - RMSE / std(y)) on the validation record, computed from the recorded validation SSE.

Run: ``python benchmarks/training.py [--quick]``; writes ``results/training.json`` and
``training.png``.
"""

from __future__ import annotations

import time

import _common as C
import _reference as R
import jax
import jax.numpy as jnp
import numpy as np
import optax

NAME = "training"
# label: (method, gradient, epochs, quick epochs, learning rate)
CONFIGS = {
    "LM (RTRL Jacobians)": ("lm", "rtrl", 300, 10, 1e-3),
    "Adam (BPTT)": ("adam", "bptt", 2000, 20, 1e-2),
    "Adam (RTRL)": ("adam", "rtrl", 2000, 20, 1e-2),
    "GD (BPTT)": ("gd", "bptt", 2000, 20, 1e-5),
}
THRESHOLDS = (50.0, 80.0, 95.0)


def fit_percent(sse, y) -> np.ndarray:
    """FIT% from sums of squared errors over a record y."""
    return 100.0 * (1.0 - np.sqrt(np.asarray(sse) / len(y)) / np.std(y))


def first_time(times, values, threshold):
    """Wall time at which `values` first reaches `threshold` (None if never)."""
    hit = np.flatnonzero(np.asarray(values) >= threshold)
    return float(times[hit[0]]) if hit.size else None


def run_one(label, seed, data, *, quick):
    import jaxdrn

    method, gradient, epochs, q_epochs, lr = CONFIGS[label]
    epochs = q_epochs if quick else epochs
    u, y, uv, yv = (jnp.asarray(data[k]) for k in ("u", "y", "u_val", "y_val"))
    model = jaxdrn.DRN(10, key=jax.random.key(seed))
    factory = {"adam": optax.adam, "gd": optax.sgd}.get(method)
    kw = dict(
        optimiser=jaxdrn.LevenbergMarquardt() if method == "lm" else factory(lr),
        gradient=gradient,
        stopping=jaxdrn.Stopping(epochs=epochs, max_fail=epochs),
        validation=(uv, yv),
    )
    t0 = time.perf_counter()
    jaxdrn.fit(model, u, y, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jaxdrn.fit(model, u, y, **kw)
    second = time.perf_counter() - t0
    h = res.history
    times = np.asarray(h["time"])
    fit_val = fit_percent(h["val_loss"], data["y_val"])
    fit_train = fit_percent(h["loss"], data["y"])
    rec = {
        "label": label,
        "method": method,
        "gradient": gradient,
        "seed": seed,
        "learning_rate": lr,
        "epochs": int(res.epochs),
        "stop_reason": res.stop_reason,
        "first_call_s": first,
        "second_call_s": second,
        "compile_overhead_s": first - second,
        "per_epoch_s": second / max(len(times), 1),
        **thin_curves(times, h["loss"], fit_val),
        "best_val_fit": float(np.max(fit_val)),
        "final_loss": float(h["loss"][-1]),
        "time_to_val_fit": {str(t): first_time(times, fit_val, t) for t in THRESHOLDS},
        "time_to_train_fit": {str(t): first_time(times, fit_train, t) for t in THRESHOLDS},
    }
    print(
        f"{label:22s} seed {seed}: {second:.2f} s ({first:.2f} s first call), "
        f"{res.epochs} epochs, {res.stop_reason}, final F {rec['final_loss']:.4g}, "
        f"best val FIT {rec['best_val_fit']:.1f}%"
    )
    return rec


def thin_curves(times, loss, val_fit, n: int = 300) -> dict:
    """The per-epoch curves at ~`n` log-spaced epochs (and the last): a small JSON."""
    k = len(times)
    idx = np.unique(np.concatenate([np.geomspace(1, k, n).astype(int) - 1, [k - 1]]))
    return {
        "epoch_index": idx.tolist(),
        "time": np.asarray(times)[idx].tolist(),
        "loss": np.asarray(loss)[idx].tolist(),
        "val_fit": np.asarray(val_fit)[idx].tolist(),
    }


def fit_first_call(data) -> dict:
    """First-call cost of ``fit`` (LM, m = 10, Q = 1000, 1 epoch): first call minus second."""
    import jaxdrn

    u, y = jnp.asarray(data["u"]), jnp.asarray(data["y"])
    model = jaxdrn.DRN(10, key=jax.random.key(123))
    out = {}
    for label, kw in (
        ("lm", dict(optimiser=jaxdrn.LevenbergMarquardt())),
        ("adam_bptt", dict(optimiser=optax.adam(1e-3), gradient="bptt")),
    ):
        kw["stopping"] = jaxdrn.Stopping(epochs=1)
        t0 = time.perf_counter()
        jaxdrn.fit(model, u, y, **kw)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jaxdrn.fit(model, u, y, **kw)
        second = time.perf_counter() - t0
        out[label] = {"first_call_s": first, "second_call_s": second, "compile_s": first - second}
    return out


def ensemble_throughput(data, *, quick: bool) -> list[dict]:
    """``fit_ensemble``: K networks trained at once (Adam, RTRL and BPTT gradients), no validation.

    Throughput counts network-steps of training: K * Q * epochs / wall seconds (second call).
    """
    import jaxdrn

    u, y = jnp.asarray(data["u"]), jnp.asarray(data["y"])
    out = []
    for K in (16,) if quick else (16, 256, 4096):
        epochs = 3 if quick else (5 if K >= 4096 else 10)
        models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(7), K), 10)
        for gradient in ("rtrl", "bptt"):
            stop = jaxdrn.Stopping(epochs=epochs)
            kw = dict(optimiser=optax.adam(1e-2), gradient=gradient, stopping=stop)
            t0 = time.perf_counter()
            jaxdrn.fit_ensemble(models, u, y, **kw)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            jaxdrn.fit_ensemble(models, u, y, **kw)
            second = time.perf_counter() - t0
            rec = {
                "K": K,
                "gradient": gradient,
                "epochs": epochs,
                "first_call_s": first,
                "second_call_s": second,
                "network_steps_per_s": K * len(data["u"]) * epochs / second,
            }
            print("fit_ensemble", rec)
            out.append(rec)
    return out


def run(quick: bool = False) -> dict:
    data = R.identification_data()
    seeds = (0,) if quick else (0, 1, 2)
    res: dict = {
        "quick": quick,
        "m": 10,
        "Q": len(data["u"]),
        "Q_val": len(data["u_val"]),
        "data": data["source"],
        "seeds": list(seeds),
        "thresholds": THRESHOLDS,
    }
    res["fit_first_call"] = fit_first_call(data)
    print("fit first call:", res["fit_first_call"])
    runs = [run_one(label, s, data, quick=quick) for label in CONFIGS for s in seeds]
    res["runs"] = runs
    summary = {}
    for label in CONFIGS:
        rs = [r for r in runs if r["label"] == label]
        t95 = [r["time_to_val_fit"]["95.0"] for r in rs]
        summary[label] = {
            "per_epoch_s_median": float(np.median([r["per_epoch_s"] for r in rs])),
            "best_val_fit_max": max(r["best_val_fit"] for r in rs),
            "best_val_fit_median": float(np.median([r["best_val_fit"] for r in rs])),
            "seeds_reaching_val_fit_95": sum(t is not None for t in t95),
            "median_time_to_val_fit_95": (
                float(np.median([t for t in t95 if t is not None]))
                if any(t is not None for t in t95)
                else None
            ),
            "time_to_val_fit": {
                str(t): _median_or_none([r["time_to_val_fit"][str(t)] for r in rs])
                for t in THRESHOLDS
            },
            "time_to_train_fit_95": _median_or_none([r["time_to_train_fit"]["95.0"] for r in rs]),
            "final_loss_median": float(np.median([r["final_loss"] for r in rs])),
        }
    res["summary"] = summary
    res["ensemble"] = ensemble_throughput(data, quick=quick)
    plot(res)
    return res


def _median_or_none(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if len(v) == len(values) and v else None


def plot(res) -> None:
    fig, (a1, a2) = C.figure(2, (12, 4.2))
    colors = dict(zip(CONFIGS, ("C0", "C1", "C2", "C3"), strict=True))
    for r in res["runs"]:
        lab = r["label"] if r["seed"] == res["seeds"][0] else None
        a1.semilogy(r["time"], r["loss"], color=colors[r["label"]], lw=1, label=lab)
        a2.plot(r["time"], np.maximum(r["val_fit"], -50), color=colors[r["label"]], lw=1, label=lab)
    a2.axhline(95, color="gray", ls=":", label="FIT 95%")
    a1.set(xscale="log", xlabel="wall time after compilation (s)", ylabel="F (SSE, training)")
    a2.set(
        xscale="log",
        xlabel="wall time after compilation (s)",
        ylabel="validation FIT %",
        ylim=(-50, 100),
    )
    C.save_figure(
        fig,
        (a1, a2),
        NAME,
        res["quick"],
        f"Training m = 10 on {res['data']} ({len(res['seeds'])} seeds, float64)",
    )


if __name__ == "__main__":
    C.main(NAME, __doc__, run)
