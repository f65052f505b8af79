"""Run every benchmark script and regenerate ``benchmarks/RESULTS.md`` (tables, headline ratios
against
the targets of the benchmark issue, plots, machine and software record).

Scripts run one after another, each in its own process (``python <script> [--quick]``), with their
output logged to ``results/logs/``. The list is ``SCRIPTS`` plus any name in ``OPTIONAL`` whose
file is
present (``plant.py``, ``scaling.py``); more can be added with ``--extra name.py``. A script writes
``results/<name>.json``; if its module defines ``markdown(result: dict) -> str``, that text is its
section of RESULTS.md, otherwise the section lists the JSON's ``summary`` (or top-level numbers).

Run: ``python benchmarks/run_all.py [--quick] [--only peers training] [--skip plant]
[--report-only]``.
``--quick`` is a smoke run: tiny sizes, results under ``results/quick/`` and
``results/quick/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import _common as C

SCRIPTS = ["peers.py", "rtrl_vs_bptt.py", "training.py"]
OPTIONAL = ["plant.py", "scaling.py"]
TIMEOUT_S = {"quick": 300, "full": 1800}


def scripts(extra=(), only=(), skip=()) -> list[str]:
    names = SCRIPTS + [s for s in OPTIONAL if (C.HERE / s).exists()] + list(extra)
    stem = lambda s: Path(s).stem
    if only:
        names = [s for s in names if stem(s) in only]
    return [s for s in names if stem(s) not in skip]


def run_script(script: str, quick: bool) -> dict:
    """Run one script in its own process; return its name, exit code and wall seconds."""
    logs = C.out_dir(quick) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    path = C.HERE / script
    src = path.read_text()
    cmd = [sys.executable, str(path)] + (["--quick"] if quick and "--quick" in src else [])
    t0 = time.perf_counter()
    print(f"== {' '.join(cmd[1:])}", flush=True)
    with open(logs / f"{path.stem}.log", "w") as log:
        # Own process group, so that a timeout also ends the script's own child processes.
        proc = subprocess.Popen(
            cmd, cwd=str(C.HERE), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        try:
            rc = proc.wait(timeout=TIMEOUT_S["quick" if quick else "full"])
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = "timeout"
    wall = time.perf_counter() - t0
    print(f"   exit {rc} after {wall:.0f} s", flush=True)
    return {"script": script, "rc": rc, "wall_s": wall, "quick_flag": "--quick" in cmd}


def load(name: str, quick: bool) -> dict | None:
    """A script's result JSON: results/quick/ for quick runs (then results/ as a fallback)."""
    for d in ([C.out_dir(True)] if quick else []) + [C.RESULTS]:
        p = d / f"{name}.json"
        if p.exists():
            return json.loads(p.read_text())
    return None


# ---------------------------------------------------------------- formatting


def x(v, digits=1) -> str:
    return "—" if v is None else f"{v:.{digits}f}×"


def verdict(ok) -> str:
    return "n/a" if ok is None else ("**met**" if ok else "**not met**")


def headline(res: dict) -> list[tuple[str, str, str, str]]:
    """(target, measured, verdict, where) rows for the issue's targets."""
    rows = []
    pe, rb, tr = res.get("peers"), res.get("rtrl_vs_bptt"), res.get("training")
    if pe:
        r = pe["ratios"]
        v = r.get("lm_per_iteration_pyrenn_over_jaxdrn")
        rows.append(
            (
                "One LM iteration ≥ 50× faster than pyrenn (float64)",
                f"{x(v)} ({C.fmt_s(pe['pyrenn']['per_iteration_s'])} vs "
                f"{C.fmt_s(pe['jaxdrn_lm']['per_iteration_s'])})",
                verdict(v and v >= 50),
                "peers",
            )
        )
        v = r.get("lm_end_to_end_pyrenn_over_jaxdrn_fresh_process")
        fresh = pe["jaxdrn_lm"].get("fresh_process", {}).get("first_call_s")
        rows.append(
            (
                f"End to end, {pe['iterations']} LM iterations incl. compilation ≥ 5× "
                "(jaxdrn: first `fit` call in a fresh process)",
                f"{x(v)} ({C.fmt_s(pe['pyrenn']['train_s'])} vs {C.fmt_s(fresh)}; "
                f"{x(r.get('lm_end_to_end_pyrenn_over_jaxdrn_first_call'))} for the first call "
                "in the warmed benchmark process)",
                verdict(v and v >= 5),
                "peers",
            )
        )
        v = r.get("torch_eager_over_jaxdrn_rtrl_grad")
        rows.append(
            (
                "PyTorch eager BPTT ≥ 50× slower per gradient than jaxdrn (one network)",
                x(v, 0) + " (vs jaxdrn RTRL)",
                verdict(v and v >= 50),
                "peers",
            )
        )
    if rb:
        s = rb["summary"]
        v = s.get("rtrl_over_bptt_K1")
        rows.append(
            (
                "RTRL gradient ≤ 1.5× BPTT's time, one network",
                x(v, 2),
                verdict(None if v is None else v <= 1.5),
                "rtrl_vs_bptt",
            )
        )
        v = s.get("rtrl_over_bptt_K256")
        rows.append(
            (
                "RTRL gradient ≤ 1.0× BPTT's time, 256 vmapped networks",
                x(v, 2),
                verdict(None if v is None else v <= 1.0),
                "rtrl_vs_bptt",
            )
        )
        g, gb = s.get("rtrl_temp_growth_Q1e3_to_1e5"), s.get("bptt_temp_growth_Q1e3_to_1e5")
        gs = s.get("rtrl_scan_temp_growth_Q1e3_to_1e5")
        rows.append(
            (
                "RTRL temp memory flat in Q (≤ 2× from Q = 1e3 to 1e5) while BPTT's grows",
                f"`loss_and_grad(method='rtrl')` {x(g)} "
                f"({C.fmt_bytes(s.get('rtrl_temp_bytes_Q1e3'))} → "
                f"{C.fmt_bytes(s.get('rtrl_temp_bytes_Q1e5'))}); BPTT {x(gb, 0)} "
                f"({C.fmt_bytes(s.get('bptt_temp_bytes_Q1e3'))} → "
                f"{C.fmt_bytes(s.get('bptt_temp_bytes_Q1e5'))})",
                verdict(None if g is None else (g <= 2 and (gb or 0) > 2)),
                "rtrl_vs_bptt",
            )
        )
        rows.append(
            (
                "(diagnosis) jaxdrn's RTRL scan alone, on data prepared outside",
                f"{x(gs)} ({C.fmt_bytes(s.get('rtrl_scan_temp_bytes_Q1e3'))} → "
                f"{C.fmt_bytes(s.get('rtrl_scan_temp_bytes_Q1e5'))})",
                verdict(None if gs is None else gs <= 2),
                "rtrl_vs_bptt",
            )
        )
        v = s.get("rtrl_throughput_K4096")
        vb = s.get("rtrl_blocked_throughput_K4096")
        ve = s.get("rtrl_ensemble_throughput_K4096")
        vv = s.get("rtrl_ensemble_vmap_throughput_K4096")
        v32 = s.get("rtrl_ensemble_f32_throughput_K4096")
        v2 = s.get("rtrl_ensemble_2dev_throughput_K4096")
        v232 = s.get("rtrl_ensemble_f32_2dev_throughput_K4096")
        vr = s.get("rtrl_ens_ref_throughput_K4096")
        m = lambda t: "—" if t is None else f"{t / 1e6:.2f} M/s"
        best64 = max([t for t in (v, vb, ve, v2) if t is not None], default=None)
        best32 = max([t for t in (v32, v232) if t is not None], default=None)
        verdict_text = verdict(best64 and best64 >= 20e6)
        if not (best64 and best64 >= 20e6) and best32 and best32 >= 20e6:
            verdict_text += " in float64; **met** in float32"
        elif v2 and v2 >= 20e6 and not (ve and ve >= 20e6):
            verdict_text += " on the 2 cores (two host devices); not on one device in float64"
        rows.append(
            (
                "Ensemble RTRL gradient throughput ≥ 20 M network-steps/s at K = 4096",
                f"`ensemble_loss_and_grad` (lane layout) float64 {m(ve)} on one device, "
                f"{m(v2)} on two host devices; float32 {m(v32)} / {m(v232)}. Before: blocked "
                f"vmap (`lanes=False`) {m(vv)}; plain vmap {m(v)}; vmap in blocks of 128 "
                f"{m(vb)} (yardstick `rtrl_ens_ref`: {m(vr)})",
                verdict_text,
                "rtrl_vs_bptt",
            )
        )
    if tr:
        v = tr["fit_first_call"]["lm"]["compile_s"]
        text, worst = f"{C.fmt_s(v)} in the benchmark process", v
        if pe and "first_call_s" in pe["jaxdrn_lm"].get("fresh_process", {}):
            cold = (
                pe["jaxdrn_lm"]["fresh_process"]["first_call_s"]
                - pe["jaxdrn_lm"]["run"]["median_s"]
            )
            text += f"; {C.fmt_s(cold)} in a fresh process (first call minus a compiled call)"
            worst = max(worst, cold)
        rows.append(
            (
                "First-call compile of `fit` ≤ 5 s (LM, m = 10, Q = 1000)",
                text,
                verdict(worst <= 5),
                "training, peers",
            )
        )
        s = tr["summary"].get("LM (RTRL Jacobians)", {})
        rows.append(
            (
                "(issue: time to validation FIT 95%, LM)",
                C.fmt_s(s.get("median_time_to_val_fit_95")) + f" (best validation FIT "
                f"{s.get('best_val_fit_max', float('nan')):.1f}%)",
                "reported",
                "training",
            )
        )
    return rows


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def section_peers(r: dict) -> str:
    chk = r["pyrenn_is_drn"]
    pr, jl, t = r["pyrenn"], r["jaxdrn_lm"], r.get("torch", {})
    lines = [
        f"m = {r['m']}, Q = {r['Q']}, data: {r['data']}; {r['iterations']} LM iterations.",
        "",
        "**pyrenn's `CreateNN([1, m, 1], dIn=[0, 1], dIntern=[], dOut=[1, 2])` is the DRN.** Its "
        "weight vector is mapped onto w1/w3/b1/w2/b2 (pyrenn's order: IW[1,1,0], IW[1,1,1], "
        "LW[1,2,1], LW[1,2,2], b1, LW[2,1,0], b2), normalisation switched off (normP = normY = 1); "
        f"{chk['n_weights_pyrenn']} weights = 6m + 1. With the same weights on the benchmark data "
        f"(Q = {chk['Q']}): layout read back through pyrenn's `w2Wb` differs by "
        f"{chk['layout_max_abs_diff']:.1e}; pyrenn's `NNOut` vs a plain NumPy eqs. (9)–(11) by "
        f"{chk['forward_max_abs_diff_vs_numpy']:.1e}; jaxdrn's model vs NumPy by "
        f"{chk.get('forward_max_abs_diff_jaxdrn_vs_numpy', float('nan')):.1e}; pyrenn's RTRL "
        f"Jacobian vs {chk['jacobian_compared_with']} by {chk['jacobian_max_abs_diff']:.1e} "
        f"(scale {chk['jacobian_scale']:.2g}); SSE {chk['sse_pyrenn']:.10g} vs "
        f"{chk['sse_numpy']:.10g}. Verdict: {'equal' if chk['equal'] else 'NOT equal'}.",
        "",
        table(
            ["", "pyrenn (NumPy, RTRL + LM)", "jaxdrn `fit(method='lm')`", "ratio"],
            [
                ["one Jacobian (RTRL pass)", C.fmt_s(pr["jacobian_s"]), "—", ""],
                [
                    "per LM iteration",
                    C.fmt_s(pr["per_iteration_s"]),
                    C.fmt_s(jl["per_iteration_s"]),
                    x(r["ratios"]["lm_per_iteration_pyrenn_over_jaxdrn"]),
                ],
                [
                    f"{r['iterations']} iterations, end to end (jaxdrn: first call in a fresh "
                    f"process)",
                    C.fmt_s(pr["train_s"]),
                    C.fmt_s(jl.get("fresh_process", {}).get("first_call_s")),
                    x(r["ratios"].get("lm_end_to_end_pyrenn_over_jaxdrn_fresh_process")),
                ],
                [
                    f"{r['iterations']} iterations, end to end (jaxdrn: fresh process, JAX "
                    f"persistent "
                    "compilation cache warm from a previous run)",
                    C.fmt_s(pr["train_s"]),
                    C.fmt_s(
                        jl.get("fresh_process", {})
                        .get("warm_persistent_cache", {})
                        .get("first_call_s")
                    ),
                    x(
                        pr["train_s"]
                        / jl.get("fresh_process", {})
                        .get("warm_persistent_cache", {})
                        .get("first_call_s", float("nan"))
                    ),
                ],
                [
                    f"{r['iterations']} iterations, end to end (jaxdrn: first call in this "
                    f"process)",
                    C.fmt_s(pr["train_s"]),
                    C.fmt_s(jl["first_call_s"]),
                    x(r["ratios"]["lm_end_to_end_pyrenn_over_jaxdrn_first_call"]),
                ],
                [
                    f"{r['iterations']} iterations, compiled (second call)",
                    C.fmt_s(pr["train_s"]),
                    C.fmt_s(jl["run"]["median_s"]),
                    x(pr["train_s"] / jl["run"]["median_s"]),
                ],
                ["final SSE", f"{pr['sse_final']:.4g}", f"{jl['sse_final']:.4g}", ""],
            ],
        ),
        "",
        "pyrenn's LM starts with damping 3.0 and divides/multiplies it by 10; jaxdrn uses "
        "trainlm's mu = 1e-3, 0.1, 10. Both do one RTRL Jacobian per iteration and one or more "
        f"loss evaluations per trial step; jaxdrn stopped with `{jl['stop']}` after "
        f"{jl['iterations_done']} iterations.",
        "",
    ]
    rows = [
        [
            f"jaxdrn `loss_and_grad(method='{k}')`",
            C.fmt_s(v["time"]["median_s"]),
            C.fmt_s(v["compile"]["compile_s"]),
            "1×"
            if k == "rtrl"
            else x(v["time"]["median_s"] / r["jaxdrn_grad"]["rtrl"]["time"]["median_s"], 2),
        ]
        for k, v in r["jaxdrn_grad"].items()
    ]
    base = r["jaxdrn_grad"]["rtrl"]["time"]["median_s"]
    for k, v in r.get("jaxdrn_grad_direct_call", {}).items():
        rows.append(
            [
                f"jaxdrn `loss_and_grad(method='{k}')` called directly (host-side input "
                "checks and dispatch each call)",
                C.fmt_s(v["median_s"]),
                "—",
                x(v["median_s"] / base, 2),
            ]
        )
    if "eager_grad" in t:
        rows.append(
            [
                "PyTorch eager BPTT (Python loop over Q, `backward()`)",
                C.fmt_s(t["eager_grad"]["median_s"]),
                "—",
                x(t["eager_grad"]["median_s"] / base, 0),
            ]
        )
    if "compiled_cell_grad" in t:
        rows.append(
            [
                "PyTorch, `torch.compile` of the step cell (Python loop over Q kept; "
                "inductor's disk cache "
                + ("warm" if t.get("inductor_cache_existed") else "cold")
                + " at the first call)",
                C.fmt_s(t["compiled_cell_grad"]["median_s"]),
                C.fmt_s(t.get("compiled_cell_first_call_s")),
                x(t["compiled_cell_grad"]["median_s"] / base, 0),
            ]
        )
    if "compile_error" in t:
        rows.append(["PyTorch `torch.compile`", "failed: " + t["compile_error"][:80], "", ""])
    if "adam" in t:
        rows.append(
            [
                f"PyTorch eager Adam step ({t['adam']['steps']} steps)",
                C.fmt_s(t["adam"]["per_step_s"]),
                "—",
                x(t["adam"]["per_step_s"] / base, 0),
            ]
        )
    lines += [
        "One gradient (F and dF/dx), one network; jaxdrn's rows are the compiled function "
        "(`jax.jit` around `loss_and_grad`, the way a training loop calls it) unless stated:",
        "",
        table(["", "median", "compile / first call", "vs jaxdrn RTRL"], rows),
        "",
        "![peers](peers.png)" if not r["quick"] else "",
        "",
    ]
    return "\n".join(lines)


def section_rtrl(r: dict) -> str:
    lines = [
        f"Around m = {r['base']['m']}, Q = {r['base']['Q']}, K = {r['base']['K']}, one axis at "
        "a time. Time = median per call; temp = XLA compiled memory analysis "
        "(`temp_size_in_bytes`); `rtrl_ref` and `rtrl_ens_ref` are benchmark-local yardsticks "
        "(not jaxdrn).",
        "",
    ]
    if "agreement" in r:
        a = r["agreement"]
        lines += [
            "All variants compute the same thing (Q = 300, m = 10, float64): max |gradient − "
            "BPTT's| "
            + ", ".join(
                f"{k[5:-8]} {v:.1e}"
                for k, v in a.items()
                if k.startswith("grad_") and k != "grad_scale"
            )
            + f" (gradient scale {a['grad_scale']:.2g}); max |Jacobian − jacfwd's| rtrl "
            f"{a['jac_rtrl_vs_jacfwd']:.1e}, jacrev {a['jac_jacrev_vs_jacfwd']:.1e}.",
            "",
        ]
    for kind, title in (("grad", "Per gradient"), ("jac", "Per Jacobian (Q × P)")):
        rows = []
        for c in r["cases"]:
            if c["kind"] != kind:
                continue
            if "skipped" in c or "error" in c:
                rows.append(
                    [
                        c["variant"],
                        c["Q"],
                        c["m"],
                        c["K"],
                        "skipped: " + c.get("skipped", c.get("error", ""))[:90],
                        "",
                        "",
                        "",
                    ]
                )
                continue
            rows.append(
                [
                    c["variant"],
                    c["Q"],
                    c["m"],
                    c["K"],
                    C.fmt_s(c["median_s"]),
                    C.fmt_bytes(c.get("temp_bytes")),
                    C.fmt_s(c.get("compile_s")),
                    f"{c['network_steps_per_s'] / 1e6:.2f}",
                ]
            )
        lines += [
            f"**{title}**",
            "",
            table(["variant", "Q", "m", "K", "time", "temp", "compile", "M net-steps/s"], rows),
            "",
        ]
    if r.get("rss"):
        rows = [
            [
                c["variant"],
                c["Q"],
                c["K"],
                C.fmt_bytes(c.get("peak_rss")),
                C.fmt_bytes(c.get("peak_rss_increase")),
                C.fmt_bytes(c.get("temp_bytes")),
            ]
            for c in r["rss"]
            if "error" not in c and "skipped" not in c
        ]
        lines += [
            "**Peak RSS** (fresh process per case; increase = peak − RSS after imports, "
            "includes compilation):",
            "",
            table(["gradient", "Q", "K", "peak RSS", "increase", "XLA temp"], rows),
            "",
        ]
    lines += ["![rtrl_vs_bptt](rtrl_vs_bptt.png)" if not r["quick"] else "", ""]
    return "\n".join(lines)


def section_training(r: dict) -> str:
    rows = []
    for label, s in r["summary"].items():
        tv = s["time_to_val_fit"]
        rows.append(
            [
                label,
                C.fmt_s(s["per_epoch_s_median"]),
                f"{s['final_loss_median']:.4g}",
                f"{s['best_val_fit_median']:.1f} / {s['best_val_fit_max']:.1f}",
                C.fmt_s(tv.get("50.0")),
                C.fmt_s(tv.get("80.0")),
                f"{C.fmt_s(s['median_time_to_val_fit_95'])} ({s['seeds_reaching_val_fit_95']}/"
                f"{len(r['seeds'])})",
                C.fmt_s(s["time_to_train_fit_95"]),
            ]
        )
    fc = r["fit_first_call"]
    ens = [
        [
            e["K"],
            e["gradient"],
            e["epochs"],
            C.fmt_s(e["second_call_s"]),
            C.fmt_s(e["first_call_s"]),
            f"{e['network_steps_per_s'] / 1e6:.2f}",
        ]
        for e in r.get("ensemble", [])
    ]
    return "\n".join(
        [
            f"m = {r['m']}, Q = {r['Q']} training / {r['Q_val']} validation samples, data: "
            f"{r['data']}; "
            f"seeds {r['seeds']}; validation stopping relaxed (max_fail = epochs), "
            f"best-by-validation "
            "model kept. Times are wall seconds after compilation (second identical call); FIT% on "
            "the validation record. Time-to columns: median over seeds, '—' where not every "
            "seed got there.",
            "",
            table(
                [
                    "method",
                    "per epoch",
                    "final F (median)",
                    "best val FIT % (median / max)",
                    "→ val FIT 50%",
                    "→ val FIT 80%",
                    "→ val FIT 95% (seeds)",
                    "→ train FIT 95%",
                ],
                rows,
            ),
            "",
            f"First call of `fit` (1 epoch, Q = {r['Q']}), minus a second identical call: "
            f"LM {C.fmt_s(fc['lm']['compile_s'])}, Adam (BPTT) "
            f"{C.fmt_s(fc['adam_bptt']['compile_s'])}.",
            "",
            "`fit_ensemble` (Adam, K networks at once, no validation): training throughput "
            "K·Q·epochs / wall time of a second identical call.",
            "",
            table(["K", "gradient", "epochs", "time", "first call", "M net-steps/s"], ens)
            if ens
            else "",
            "",
            "![training](training.png)" if not r["quick"] else "",
            "",
        ]
    )


def section_generic(name: str, r: dict) -> str:
    body = r.get("summary") or {
        k: v for k, v in r.items() if isinstance(v, (int, float, str)) and k != "benchmark"
    }
    rows = [[k, json.dumps(v, default=str)[:200]] for k, v in body.items()]
    png = (
        f"![{name}]({name}.png)" if (C.HERE / f"{name}.png").exists() and not r.get("quick") else ""
    )
    return "\n".join([table(["quantity", "value"], rows) if rows else "(no summary)", "", png, ""])


RENDER = {"peers": section_peers, "rtrl_vs_bptt": section_rtrl, "training": section_training}
TITLES = {
    "peers": "jaxdrn against pyrenn and PyTorch (`peers.py`)",
    "rtrl_vs_bptt": "RTRL against BPTT (`rtrl_vs_bptt.py`)",
    "training": "Training cost (`training.py`)",
    "plant": "Plant: batched simulation against MuJoCo (`plant.py`)",
    "scaling": "Scaling across devices (`scaling.py`)",
}


def section(name: str, r: dict) -> str:
    if name in RENDER:
        return RENDER[name](r)
    try:  # a script may render its own section
        mod = importlib.import_module(name)
        if hasattr(mod, "markdown"):
            return mod.markdown(r)
    except Exception as err:  # noqa: BLE001 - fall back to the generic table
        print(f"   {name}.markdown unavailable: {err}")
    return section_generic(name, r)


def report(names: list[str], quick: bool, runs: list[dict]) -> Path:
    res = {Path(s).stem: load(Path(s).stem, quick) for s in names}
    env = next((r["environment"] for r in res.values() if r), C.environment())
    parts = [
        "# Benchmark results"
        + (" (quick smoke run — tiny sizes, not the results)" if quick else ""),
        "",
        f"Generated by `python benchmarks/run_all.py{' --quick' if quick else ''}` on "
        f"{env['date_utc']}. Regenerate with the `bench` extra installed (see "
        f"`benchmarks/README.md`).",
        "",
        "**Machine:** " + f"{env['cpu_model']}, {env['cpu_cores']} cores; {env['platform']}; "
        f"Python {env['python']}; jax {env['jax']} / jaxlib {env['jaxlib']} "
        f"({env['jax_backend']}); "
        f"numpy {env['numpy']}; equinox {env.get('equinox')}; torch {env.get('torch')}; pyrenn "
        f"{env.get('pyrenn')}; mujoco {env.get('mujoco')}; precision **{env['precision']}**; "
        f"thread env {json.dumps({k: v for k, v in env['env'].items() if v})}.",
        "",
        "**Caveat:** absolute times on a 2-core machine are noisy (we saw ±50% between identical "
        "runs while other jobs shared it; sections not re-run by this invocation say when their "
        "script ran); ratios are measured in "
        "the same process, back to back, and are more trustworthy than absolute numbers. Each "
        "number is a median over repeats after compilation, every call ending in "
        "`jax.block_until_ready`; compilation is timed separately.",
        "",
        "## Headline: the benchmark issue's targets",
        "",
        table(["target", "measured", "verdict", "script"], headline(res)),
        "",
    ]
    ran = {Path(r["script"]).stem for r in runs}
    for name, r in res.items():
        parts += [f"## {TITLES.get(name, name)}", ""]
        if r and runs and name not in ran:
            parts += [
                f"_Not re-run by this invocation: results of an earlier run of `{name}.py` "
                f"({r['environment']['date_utc']})._",
                "",
            ]
        parts.append(
            (section(name, r).rstrip() + "\n")
            if r
            else "_No result file: the script did not run or failed (see results/logs)._\n"
        )
    if runs:
        parts += [
            "## Script runs",
            "",
            table(
                ["script", "exit", "wall"],
                [[r["script"], r["rc"], f"{r['wall_s']:.0f} s"] for r in runs],
            ),
            "",
        ]
    path = (C.out_dir(True) if quick else C.HERE) / "RESULTS.md"
    path.write_text("\n".join(parts))
    print(f"wrote {path}")
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run with tiny sizes")
    ap.add_argument("--only", nargs="*", default=(), help="script names (without .py) to run")
    ap.add_argument("--skip", nargs="*", default=(), help="script names to skip")
    ap.add_argument("--extra", nargs="*", default=(), help="more scripts in benchmarks/ to run")
    ap.add_argument("--report-only", action="store_true", help="only regenerate RESULTS.md")
    args = ap.parse_args(argv)
    names = scripts(args.extra, args.only, args.skip)
    if args.report_only:  # keep the record of the last real run
        runs = (load("run_all", args.quick) or {}).get("runs", [])
    else:
        runs = [run_script(s, args.quick) for s in names]
        C.write_json("run_all", {"quick": args.quick, "runs": runs})
    report(scripts(args.extra), args.quick, runs)


if __name__ == "__main__":
    main()
