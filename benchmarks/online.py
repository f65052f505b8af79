"""Online identification: per-sample update time and memory, against re-fitting over a window.

What each "per-sample update" costs, for a SISO DRN with m hidden neurons (P = 6 m + 1):
- ``online_rls``: ``jaxdrn.fit_online``'s compiled scan (RLS with forgetting on the RTRL
  sensitivities of eq. 14), its time over a record of ``Q_ONLINE`` samples divided by Q; and
  ``online_gradient`` the same with the plain gradient rule;
- ``stepwise_call``: one call of the step-wise ``OnlineRLS.update`` under ``jax.jit`` from Python
  (what a control loop pays, dispatch included);
- (a) ``window_bptt``: after every sample, one reverse-mode gradient of F (eq. 12) over the last W
  samples (``loss_and_grad(method="bptt")``);
- (b) ``window_rtrl``: one batch-RTRL gradient over the window (``loss_and_grad(method="rtrl")``),
  and ``window_rtrl_gn`` one Gauss-Newton pass (J^T J, J^T r, what one LM iteration needs).
A re-fit needs many such passes per sample; one pass is the baselines' lower bound, so their
ratios to the online update are lower bounds too.

Memory: XLA's ``temp_size_in_bytes`` of each compiled function: the online scan for Q in
``Q_MEMORY`` (flat: the carry holds one step), the window passes against W.

Axes (around m = 10, W = 200): W in {50, 200, 1000}, m in {5, 10, 20, 40}. Compile first, then the
median of repeats of ``block_until_ready``; float64. The machine may be shared: compare ratios.

Tracking: ``examples/online_payload.py`` run as it is, with ``--variants`` on full runs (a DRN
trained off line at the nominal payload, then identified on line while the payload drifts from 0
to 2 kg, and after a 1.5 kg step; the floor of the plant's deterministic part; the other
structures and rules on further drift records); its per-quarter RMSE, floor, forgetting-factor
sweep and variants go into the JSON, its figure to ``docs/online_payload.png`` (full runs).
The tracking part alone: ``python examples/online_payload.py --variants --out DIR``.

Run: ``python benchmarks/online.py [--quick]``; writes ``results/online.json``.
"""

from __future__ import annotations

import importlib.util
import shutil
import tempfile
from pathlib import Path

import _common as C
import jax
import jax.numpy as jnp

import jaxdrn as jd
from jaxdrn._loss import as_dataset
from jaxdrn._online_fit import _run
from jaxdrn._rtrl import gauss_newton

NAME = "online"
TITLE = "Online identification (RTRL sample by sample)"
EXAMPLE = C.HERE.parent / "examples" / "online_payload.py"
FIGURE = C.HERE.parent / "docs" / "online_payload.png"


def _data(q, seed=0, n=1):
    shape = (q,) if n == 1 else (q, n)
    u = jax.random.uniform(jax.random.PRNGKey(seed), shape, minval=-1.0, maxval=1.0)
    y = jd.DRN(10, key=jax.random.PRNGKey(seed + 1), n_in=n, n_out=n)(u)
    return u, y


def _online_case(m, q, rule, repeats, n=1):
    model = jd.DRN(m, key=jax.random.PRNGKey(0), n_in=n, n_out=n)
    u, y = _data(q, n=n)
    state = rule.init(model)
    fn = lambda st, uu, yy: _run(rule, st.model, st, uu, yy)[1]
    compiled, rec = C.compile_stats(fn, state, u, y)
    t = C.time_median(lambda: compiled(state, u, y), repeats=repeats)
    return {
        **rec, **t, "per_sample_s": t["median_s"] / q, "Q": q, "m": m, "P": model.n_params,
        "n_out": n,
    }  # fmt: skip


def _stepwise_case(m, repeats):
    model = jd.DRN(m, key=jax.random.PRNGKey(0))
    rule = jd.OnlineRLS()
    # the rule closed over (constants): a call then flattens only the state (the form the docs
    # recommend; eqx.filter_jit(rule.update) also re-flattens the rule on every call)
    update = jax.jit(lambda s, u_t, y_t: rule.update(s, u_t, y_t))
    state = rule.init(model)
    u, y = jnp.asarray(0.3), jnp.asarray(0.1)
    state, _ = update(state, u, y)
    box = [state]

    def call():
        box[0], c = update(box[0], u, y)
        return c

    t = C.time_median(lambda: [call() for _ in range(100)][-1], repeats=repeats)
    return {**t, "per_sample_s": t["median_s"] / 100, "m": m}


def _window_case(m, w, kind, repeats):
    model = jd.DRN(m, key=jax.random.PRNGKey(0))
    u, y = _data(w)
    if kind == "gn":
        fn = lambda mm, uu, yy: gauss_newton(mm, as_dataset(mm, uu, yy))
    else:
        fn = lambda mm, uu, yy: jd.loss_and_grad(mm, uu, yy, method=kind)
    compiled, rec = C.compile_stats(fn, model, u, y)
    t = C.time_median(lambda: compiled(model, u, y), repeats=repeats)
    return {**rec, **t, "per_sample_s": t["median_s"], "W": w, "m": m}


def run(quick: bool) -> dict:
    windows = (50, 200) if quick else (50, 200, 1000)
    hiddens = (5, 10) if quick else (5, 10, 20, 40)
    q_online = 1000 if quick else 20000
    q_memory = (1000, 10000) if quick else (1000, 10000, 100000)
    repeats = 3 if quick else 9
    rls, grad = jd.OnlineRLS(), jd.OnlineGradient(1e-3)
    out: dict = {"quick": quick, "Q_online": q_online, "cases": []}
    add = lambda variant, **rec: out["cases"].append({"variant": variant, **rec})
    for m in hiddens:
        add("online_rls", **_online_case(m, q_online, rls, repeats))
        add("online_gradient", **_online_case(m, q_online, grad, repeats))
        add("stepwise_call", **_stepwise_case(m, repeats))
        for kind, variant in (
            ("bptt", "window_bptt"),
            ("rtrl", "window_rtrl"),
            ("gn", "window_rtrl_gn"),
        ):
            for w in windows if m == 10 else (200,):
                add(variant, **_window_case(m, w, kind, repeats))
        print(f"m = {m} done", flush=True)
    # the payload example's network: two inputs, two outputs (the RLS gain solves 2 x 2)
    post = jd.OnlineRLS(0.998, init_cov=0.001, feedback="a posteriori")
    add("online_rls_mimo", **_online_case(10, q_online, post, repeats, n=2))
    for q in q_memory:
        rec = _online_case(10, q, rls, 1)
        add("online_rls_memory", **{k: rec[k] for k in ("Q", "m", "temp_bytes", "output_bytes")})
    out["tracking"] = _tracking(quick)
    out["summary"] = _summary(out["cases"])
    return out


def _tracking(quick: bool) -> dict:
    """Run the payload-tracking example; its figure goes next to the docs page (full runs)."""
    spec = importlib.util.spec_from_file_location("online_payload", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    with tempfile.TemporaryDirectory() as folder:
        result = example.main(["--out", folder, "--variants"] + (["--quick"] if quick else []))
        figure = C.out_dir(True) / FIGURE.name if quick else FIGURE
        shutil.copyfile(Path(folder) / FIGURE.name, figure)
    return result


def _find(cases, variant, **keys):
    for c in cases:
        if c["variant"] == variant and all(c.get(k) == v for k, v in keys.items()):
            return c
    return None


def _summary(cases) -> dict:
    on = _find(cases, "online_rls", m=10)
    mem = [c for c in cases if c["variant"] == "online_rls_memory"]
    s = {
        "online_rls_m10_per_sample_us": on["per_sample_s"] * 1e6,
        "online_rls_m10_P": on["P"],
        "stepwise_call_m10_us": _find(cases, "stepwise_call", m=10)["per_sample_s"] * 1e6,
        "online_temp_bytes_by_Q": {str(c["Q"]): c.get("temp_bytes") for c in mem},
        "online_temp_flat_in_Q": len({c.get("temp_bytes") for c in mem}) == 1,
    }
    for variant in ("window_bptt", "window_rtrl", "window_rtrl_gn"):
        c = _find(cases, variant, m=10, W=200)
        s[f"{variant}_W200_over_online"] = c["per_sample_s"] / on["per_sample_s"]
    return s


def headline(result: dict) -> list[dict]:
    """Headline rows: the per-sample update time, flat memory, and the tracking ratio."""
    s = result["summary"]
    rows = [
        {
            "target": "online update of a 10-neuron DRN (61 parameters) <= 20 µs per sample",
            "measured": f"{s['online_rls_m10_per_sample_us']:.1f} µs (RLS, compiled scan)",
            "verdict": s["online_rls_m10_per_sample_us"] <= 20.0,
        },
        {
            "target": "online memory independent of the record length",
            "measured": "XLA temp "
            + ", ".join(
                f"{C.fmt_bytes(b)} at Q = {q}" for q, b in s["online_temp_bytes_by_Q"].items()
            ),
            "verdict": s["online_temp_flat_in_Q"],
        },
    ]
    drift = result["tracking"]["records"]["drift"]
    # The default was chosen on three records; the confirmation records were never used to choose,
    # so their mean and worst ratio are the claim, the headline record one instance of it.
    confirm = result["tracking"].get("variants", {}).get("confirmation")
    for j, (joint, entry) in enumerate(drift.items()):
        ratio = entry["last_quarter_ratio"]
        floor = entry["floor"]["rmse"][3] / entry["frozen"]["rmse"][3]
        measured = (
            f"{entry['online']['rmse'][3]:.4f} / {entry['frozen']['rmse'][3]:.4f}"
            f" rad = {ratio:.2f} (plant floor {floor:.2f})"
        )
        verdict = ratio <= 0.25
        if confirm:
            others = [r[j] for r in confirm["ratio"]]
            measured += (
                f"; {len(others)} further records: mean {sum(others) / len(others):.2f},"
                f" worst {max(others):.2f}"
            )
            verdict = verdict and max(others) <= 0.25
        rows.append(
            {
                "target": f"0-2 kg payload drift, {joint}: online last-quarter error <= 1/4 frozen",
                "measured": measured,
                "verdict": verdict,
            }
        )
    return rows


def blocks(result: dict) -> dict[str, str]:
    """Generated blocks of docs/online.md: timing and memory, tracking, forgetting sweep,
    variants."""
    tr = result["tracking"]
    out = {
        "online-cost": markdown(result),
        "online-tracking": _tracking_table(tr),
        "online-forgetting": _sweep_table(tr),
    }
    if "variants" in tr:
        out["online-variants"] = _variants_table(tr)
    return out


def _setting(tr: dict) -> str:
    st = tr["settings"]
    return (
        f"{st['model'].upper()} DRN, OnlineRLS (forgetting {st['forgetting']}, init_cov "
        f"{st['init_cov']}, {st['feedback']} feedback)"
    )


def _tracking_table(tr: dict) -> str:
    joints = lambda rec: {k: v for k, v in rec.items() if k.startswith("joint")}
    lines = [
        "RMSE [rad] of the free-run error per quarter of the record, frozen DRN → DRN identified "
        f"on line ({_setting(tr)}); {tr['settings']['samples']} samples at dt = 0.05 s. "
        "Frozen network's validation FIT at the nominal payload: "
        + ", ".join(f"{v:.1f}%" for v in tr["validation_fit_nominal"])
        + ". Floor: the plant's deterministic part with the payload schedule known, against the "
        "full plant (what a model driven by the command alone can reach at best).",
        "",
        "| record | joint | 1st quarter | 2nd | 3rd | 4th | 4th: online / frozen "
        "| 4th: floor (/ frozen) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in tr["records"].items():
        for joint, e in joints(rec).items():
            pairs = zip(e["frozen"]["rmse"], e["online"]["rmse"], strict=True)
            cells = [f"{f:.4f} → {o:.4f}" for f, o in pairs]
            floor = e["floor"]["rmse"][3]
            cells.append(f"{e['last_quarter_ratio']:.2f}")
            cells.append(f"{floor:.4f} ({floor / e['frozen']['rmse'][3]:.2f})")
            lines.append(f"| {name} | {joint} | " + " | ".join(cells) + " |")
    ref = tr.get("reference")
    if ref:
        kg = next(iter(ref.values()))["payload_kg"]
        lines += [
            "",
            f"Reference at a constant {kg} kg payload (on top of the default M_u), RMSE [rad] on "
            "a record of its own: the frozen DRN → the same DRN re-trained off line (LM) on "
            "another record at that payload: "
            + ", ".join(
                f"{j} {r['frozen_rmse']:.4f} → {r['refit_rmse']:.4f}" for j, r in ref.items()
            )
            + ".",
        ]
    return "\n".join(lines)


def _sweep_table(tr: dict) -> str:
    sw = tr["forgetting_sweep"]
    joints = [f"joint {j + 1}" for j in range(len(sw["frozen_last_quarter_rmse"]))]
    lines = [
        f"Last-quarter RMSE [rad] on the drift record against the forgetting factor ({_setting(tr)}"
        " otherwise; frozen: "
        + ", ".join(
            f"{j} {v:.4f}" for j, v in zip(joints, sw["frozen_last_quarter_rmse"], strict=True)
        )
        + ").",
        "",
        "| forgetting | memory ≈ 1/(1-λ) [samples] | " + " | ".join(joints) + " |",
        "|---|---|" + "---|" * len(joints),
    ]
    for lam, rmse in zip(sw["forgetting"], sw["online_last_quarter_rmse"], strict=True):
        memory = "∞" if lam >= 1.0 else f"{1.0 / (1.0 - lam):.0f}"
        lines.append(f"| {lam} | {memory} | " + " | ".join(f"{v:.4f}" for v in rmse) + " |")
    return "\n".join(lines)


def _variants_table(tr: dict) -> str:
    va = tr["variants"]
    cf = va["confirmation"]
    mean = lambda rows, j: sum(r[j] for r in rows) / len(rows)
    lines = [
        "Last-quarter error online / frozen on the 0 → 2 kg drift, each variant against its own "
        f"frozen network (trained as above), mean over {len(va['keys'])} drift records "
        f"(command seeds {', '.join(map(str, va['keys']))}; the default was chosen on these), "
        "the spread in brackets (min–max).",
        "",
        "| variant | joint 1 | joint 2 |",
        "|---|---|---|",
    ]
    for row in va["rows"]:
        cells = []
        for j in (0, 1):
            col = [r[j] for r in row["ratios"]]
            cells.append(f"{mean(row['ratios'], j):.3f} ({min(col):.3f}–{max(col):.3f})")
        lines.append(f"| {row['variant']} | " + " | ".join(cells) + " |")
    if cf["keys"]:
        lines += [
            "",
            f"The default on {len(cf['keys'])} further drift records kept for confirmation "
            f"(seeds {', '.join(map(str, cf['keys']))}), mean (min–max):",
            "",
            "| joint | online / frozen | online [rad] | frozen [rad] | floor [rad] |",
            "|---|---|---|---|---|",
        ]
        for j in (0, 1):
            col = [r[j] for r in cf["ratio"]]
            lines.append(
                f"| joint {j + 1} | {mean(cf['ratio'], j):.3f} ({min(col):.3f}–{max(col):.3f}) "
                f"| {mean(cf['online'], j):.4f} | {mean(cf['frozen'], j):.4f} "
                f"| {mean(cf['floor'], j):.4f} |"
            )
    return "\n".join(lines)


def markdown(result: dict) -> str:
    """The RESULTS.md section: per-sample time and temp memory tables."""
    cases = result["cases"]
    lines = [
        f"Per-sample cost of online identification (`fit_online`, record of "
        f"{result['Q_online']} samples) against one pass over a sliding window of W samples after "
        "every sample (a re-fit's lower bound). Median of repeats, float64; "
        f"machine: {result['environment']['cpu_model']}, {result['environment']['cpu_cores']} "
        "cores (possibly shared: compare ratios).",
        "",
        "| m | P | online RLS | online gradient | step-wise call | BPTT window W=200 "
        "| RTRL window W=200 | RTRL Gauss-Newton W=200 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in sorted({c["m"] for c in cases if c["variant"] == "online_rls"}):
        row = [_find(cases, v, m=m) for v in ("online_rls", "online_gradient", "stepwise_call")]
        row += [
            _find(cases, v, m=m, W=200) for v in ("window_bptt", "window_rtrl", "window_rtrl_gn")
        ]
        cells = [C.fmt_s(c["per_sample_s"]) if c else "—" for c in row]
        lines.append(f"| {m} | {row[0]['P']} | " + " | ".join(cells) + " |")
    lines += ["", "Against the window length (m = 10): time per sample and XLA temp memory.", ""]
    lines += ["| W | BPTT | BPTT temp | RTRL | RTRL temp | RTRL GN | RTRL GN temp |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for w in sorted({c["W"] for c in cases if c["variant"] == "window_bptt" and c["m"] == 10}):
        cells = []
        for v in ("window_bptt", "window_rtrl", "window_rtrl_gn"):
            c = _find(cases, v, m=10, W=w)
            cells += [C.fmt_s(c["per_sample_s"]), C.fmt_bytes(c.get("temp_bytes"))]
        lines.append(f"| {w} | " + " | ".join(cells) + " |")
    mimo = _find(cases, "online_rls_mimo")
    if mimo:
        lines += [
            "",
            f"MIMO DRN (2 inputs, 2 outputs, m = 10, P = {mimo['P']}, a-posteriori feedback, the "
            f"payload example's network): {C.fmt_s(mimo['per_sample_s'])} per sample.",
        ]
    mem = result["summary"]["online_temp_bytes_by_Q"]
    lines += [
        "",
        "Online scan temp memory against the record length Q (m = 10): "
        + ", ".join(f"Q = {q}: {C.fmt_bytes(b)}" for q, b in mem.items())
        + ".",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    C.main(NAME, __doc__, run)
