"""Run the benchmark scripts, write ``benchmarks/RESULTS.md`` and the generated blocks of the docs.

Every ``benchmarks/<name>.py`` whose name does not start with ``_`` is a benchmark script (so a new
script joins by existing; helpers are ``_common.py``, ``_reference.py``). Each runs in its own
process (``python <name>.py [--quick]``, log in ``results/logs/``) and writes
``results/<name>.json`` through ``_common.write_json``. A script may also define, at module level:

- ``markdown(result: dict) -> str``: its section of RESULTS.md (otherwise the JSON's ``summary``
  is tabulated);
- ``headline(result: dict) -> list[dict]``: rows of the headline table, each
  ``{"target", "measured", "verdict" (True / False / None), "detail" (optional)}``;
- ``blocks(result: dict) -> dict[str, str]``: named Markdown blocks for the docs (see below);
- ``TITLE``: its section title.

A script that cannot run here (a GPU benchmark on a CPU machine, a missing optional peer) exits 0
after writing ``{"skipped": "<reason>"}``; it is then listed under "Not run here" instead of
getting a section. A script without a result file is listed there too. Missing scripts are
simply absent.

**Generated blocks.** README.md and docs/*.md show benchmark numbers only between markers

    <!-- BEGIN generated: NAME (python benchmarks/run_all.py --report-only) -->
    ...
    <!-- END generated: NAME -->

and every full or ``--report-only`` run rewrites those blocks from results/*.json
(``tests/test_docs.py`` checks that they are current, so a hand edit or a stale block fails).

Run: ``python benchmarks/run_all.py [--quick] [--only NAME ...] [--skip NAME ...]
[--report-only]``. ``--quick`` is a smoke run: tiny sizes, results and RESULTS.md under
``results/quick/``; it never touches the docs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import _common as C

# Report order; scripts not listed here follow in alphabetical order.
ORDER = ["peers", "rtrl_vs_bptt", "training", "plant", "scaling", "online"]
ORDER += ["physics", "physics_recovery", "grey_box", "limits", "gpu"]
TIMEOUT_S = {"quick": 300, "full": 1800}
ROOT = C.HERE.parent
# Files whose generated blocks run_all rewrites (and tests/test_docs.py checks).
DOC_FILES = ["README.md", "docs/*.md"]


def discover() -> list[str]:
    """The benchmark scripts present in benchmarks/, in report order (names without .py)."""
    found = {p.stem for p in C.HERE.glob("*.py") if not p.name.startswith("_")} - {"run_all"}
    rank = {n: i for i, n in enumerate(ORDER)}
    return sorted(found, key=lambda n: (rank.get(n, len(ORDER)), n))


def select(names, only=(), skip=()) -> list[str]:
    stems = [Path(n).stem for n in names]
    if only:
        stems = [n for n in stems if n in {Path(o).stem for o in only}]
    return [n for n in stems if n not in {Path(s).stem for s in skip}]


def run_script(name: str, quick: bool) -> dict:
    """Run one script in its own process; return its name, exit code and wall seconds."""
    logs = C.out_dir(quick) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    path = C.HERE / f"{name}.py"
    cmd = [sys.executable, str(path)] + (
        ["--quick"] if quick and "--quick" in path.read_text() else []
    )
    t0 = time.perf_counter()
    print(f"== {' '.join(cmd[1:])}", flush=True)
    with open(logs / f"{name}.log", "w") as log:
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
    return {"script": f"{name}.py", "rc": rc, "wall_s": wall, "quick_flag": "--quick" in cmd}


def load(name: str, quick: bool) -> dict | None:
    """A script's result JSON: results/quick/ for quick runs (then results/ as a fallback)."""
    for d in ([C.RESULTS / "quick"] if quick else []) + [C.RESULTS]:
        p = d / f"{name}.json"
        if p.exists():
            return json.loads(p.read_text())
    return None


def load_all(names, quick: bool = False) -> dict[str, dict]:
    """name -> result for every script in `names` that has a result file."""
    return {n: r for n in names if (r := load(n, quick)) is not None}


def measured(res: dict[str, dict]) -> dict[str, dict]:
    """The results of scripts that ran (not those that wrote only `{"skipped": reason}`)."""
    return {n: r for n, r in res.items() if not r.get("skipped")}


def hook(name: str, attr: str):
    """A script's optional module-level `attr` (markdown, headline, blocks, TITLE), or None.

    The source is checked first so that scripts without the hook are never imported (importing
    one pulls in jax, jaxdrn and possibly optional peers).
    """
    path = C.HERE / f"{name}.py"
    if not path.exists() or not re.search(rf"^(def |){attr}\b", path.read_text(), re.M):
        return None
    try:
        if str(C.HERE) not in sys.path:
            sys.path.insert(0, str(C.HERE))
        return getattr(importlib.import_module(name), attr, None)
    except Exception as err:  # noqa: BLE001 - a broken hook must not stop the report
        print(f"   {name}.{attr} unavailable: {err!r}")
        return None


# ---------------------------------------------------------------- formatting


def x(v, digits=1) -> str:
    return "—" if v is None else f"{v:.{digits}f}×"


def verdict(ok) -> str:
    if isinstance(ok, str):
        return ok
    return "n/a" if ok is None else ("**met**" if ok else "**not met**")


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def row(target, measured, ok, script, detail=None) -> dict:
    return {
        "target": target,
        "measured": measured,
        "verdict": ok,
        "script": script,
        "detail": detail,
    }


def headline(res: dict) -> list[dict]:
    """The headline rows: the performance targets of jaxdrn's benchmark issue, then any script's
    own `headline(result)` rows. `measured` is short (README, docs); `detail` adds context
    (RESULTS.md only)."""
    rows = []
    pe, rb, tr = res.get("peers"), res.get("rtrl_vs_bptt"), res.get("training")
    if pe:
        r, jl = pe["ratios"], pe["jaxdrn_lm"]
        v = r.get("lm_per_iteration_pyrenn_over_jaxdrn")
        rows.append(
            row(
                "one LM iteration vs pyrenn's `train_LM` (same network and data): ≥ 50× faster",
                f"{x(v)} ({C.fmt_s(jl['per_iteration_s'])} vs "
                f"{C.fmt_s(pe['pyrenn']['per_iteration_s'])})",
                v and v >= 50,
                "peers",
            )
        )
        v = r.get("lm_end_to_end_pyrenn_over_jaxdrn_fresh_process")
        fresh = jl.get("fresh_process", {}).get("first_call_s")
        rows.append(
            row(
                f"{pe['iterations']} LM iterations end to end, with compilation, in a fresh "
                "process: ≥ 5× faster than pyrenn",
                f"{x(v)} ({C.fmt_s(fresh)} vs {C.fmt_s(pe['pyrenn']['train_s'])})",
                v and v >= 5,
                "peers",
                f"{x(r.get('lm_end_to_end_pyrenn_over_jaxdrn_first_call'))} for the first call "
                "in the warmed benchmark process",
            )
        )
        v = r.get("torch_eager_over_jaxdrn_rtrl_grad")
        rows.append(
            row(
                "one gradient vs PyTorch eager BPTT (one network): ≥ 50× faster",
                x(v, 0),
                v and v >= 50,
                "peers",
                "jaxdrn's RTRL `loss_and_grad`, compiled",
            )
        )
    if rb:
        s = rb["summary"]
        v1, v256 = s.get("rtrl_over_bptt_K1"), s.get("rtrl_over_bptt_K256")
        if v1 is not None and v256 is not None:
            rows.append(
                row(
                    "RTRL / BPTT gradient time: one network ≤ 1.5×; 256 vmapped ≤ 1.0×",
                    f"{x(v1, 2)}; {x(v256, 2)}",
                    v1 <= 1.5 and v256 <= 1.0,
                    "rtrl_vs_bptt",
                )
            )
        g, gb = s.get("rtrl_temp_growth_Q1e3_to_1e5"), s.get("bptt_temp_growth_Q1e3_to_1e5")
        if g is not None:
            rows.append(
                row(
                    "RTRL temporary memory from Q = 1e3 to 1e5: ≤ 2× (while BPTT's grows)",
                    f"`loss_and_grad`: {x(g)} ({C.fmt_bytes(s.get('rtrl_temp_bytes_Q1e5'))}); "
                    f"BPTT {x(gb, 0)}",
                    g <= 2 and (gb or 0) > 2,
                    "rtrl_vs_bptt",
                    f"BPTT {C.fmt_bytes(s.get('bptt_temp_bytes_Q1e3'))} → "
                    f"{C.fmt_bytes(s.get('bptt_temp_bytes_Q1e5'))}; jaxdrn's RTRL scan alone, on "
                    f"data prepared outside: {x(s.get('rtrl_scan_temp_growth_Q1e3_to_1e5'))}",
                )
            )
        m = lambda t: "—" if t is None else f"{t / 1e6:.1f} M/s"
        ve, v2 = (
            s.get("rtrl_ensemble_throughput_K4096"),
            s.get("rtrl_ensemble_2dev_throughput_K4096"),
        )
        v32 = s.get("rtrl_ensemble_f32_throughput_K4096")
        v232 = s.get("rtrl_ensemble_f32_2dev_throughput_K4096")
        if ve is not None:
            best = max(t for t in (ve, v2) if t is not None)
            one_core = "" if ve >= 20e6 else " (one device in float64: not met)"
            rows.append(
                row(
                    "RTRL gradients of K = 4096 networks (`ensemble_loss_and_grad`): "
                    "≥ 20 M network-steps/s on the machine",
                    f"float64 {m(ve)} on one device, {m(v2)} on two host devices; float32 "
                    f"{m(v32)} / {m(v232)}",
                    ("**met**" + one_core) if best >= 20e6 else False,
                    "rtrl_vs_bptt",
                    f"before the lane layout: blocked vmap (`lanes=False`) "
                    f"{m(s.get('rtrl_ensemble_vmap_throughput_K4096'))}, plain vmap "
                    f"{m(s.get('rtrl_throughput_K4096'))}; benchmark-local yardstick "
                    f"`rtrl_ens_ref` {m(s.get('rtrl_ens_ref_throughput_K4096'))}",
                )
            )
    if tr:
        v = tr["fit_first_call"]["lm"]["compile_s"]
        text, worst, detail = f"{C.fmt_s(v)}", v, "in the benchmark process"
        if pe and "first_call_s" in pe["jaxdrn_lm"].get("fresh_process", {}):
            cold = (
                pe["jaxdrn_lm"]["fresh_process"]["first_call_s"]
                - pe["jaxdrn_lm"]["run"]["median_s"]
            )
            text = f"{C.fmt_s(cold)} in a fresh process; {C.fmt_s(v)} in the benchmark process"
            detail = "first call minus a compiled call"
            worst = max(worst, cold)
        rows.append(
            row(
                f"first call of `fit` (LM, m = {tr['m']}, Q = {tr['Q']}): ≤ 5 s",
                text,
                worst <= 5,
                "training, peers",
                detail,
            )
        )
    for name, r in res.items():
        fn = hook(name, "headline")
        if fn is not None and not r.get("skipped"):
            for item in fn(r):
                rows.append({"script": name, "detail": None, **item})
    return rows


def headline_table(rows: list[dict], detail: bool) -> str:
    if detail:
        body = [
            [r["target"], r["measured"] + (f" — {r['detail']}" if r.get("detail") else ""),
             verdict(r["verdict"]), r["script"]]
            for r in rows
        ]  # fmt: skip
        return table(["target", "measured", "verdict", "script"], body)
    return table(
        ["target", "measured", "verdict"],
        [[r["target"], r["measured"], verdict(r["verdict"])] for r in rows],
    )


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
            ["", "pyrenn (NumPy, RTRL + LM)", f"`{jl.get('impl', 'jaxdrn.fit')}`", "ratio"],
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


def _num(v) -> str:
    return f"{v:.0e}".replace("e+0", "e") if isinstance(v, int) and v >= 10000 else str(v)


def _why(reasons: dict[str, list[str]]) -> str:
    """The reasons cells were not run, each once with the variants it applies to. A variant whose
    reasons differ only in sizes gets the part they share."""
    by_text: dict[str, list[str]] = {}
    for variant, texts in reasons.items():
        unique = list(dict.fromkeys(texts))
        text = unique[0] if len(unique) == 1 else unique[0].split(": ")[0]
        by_text.setdefault(text.rstrip("."), []).append(f"`{variant}`")
    return "; ".join(f"{', '.join(v)}: {t}" for t, v in by_text.items())


def section_rtrl(r: dict) -> str:
    """One table per swept axis, the fixed sizes stated once in its caption; variants as rows and
    the axis values as columns; a variant that did not run at some size shows "—" (the reasons
    listed once under the table), and one that ran at none is left out."""
    base = r["base"]
    lines = [
        "Sweeps around m = {m}, Q = {Q}, K = {K}, one axis at a time (float64). Each cell: median "
        "time per call, then XLA's temporary memory (compiled memory analysis, "
        "`temp_size_in_bytes`). `rtrl_ref` and `rtrl_ens_ref` are benchmark-local yardsticks, not "
        "jaxdrn.".format(**base),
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
    compile_s = [c["compile_s"] for c in r["cases"] if "compile_s" in c and "median_s" in c]
    kinds = (("grad", "gradient (F and dF/dx)"), ("jac", "Jacobian (Q × P)"))
    for kind, what in kinds:
        for axis, values in r["axes"].items():
            fixed = ", ".join(f"{k} = {_num(v)}" for k, v in base.items() if k != axis)
            cases = [
                c for c in r["cases"]
                if c["kind"] == kind and all(c[k] == v for k, v in base.items() if k != axis)
                and c[axis] in values
            ]  # fmt: skip
            variants = list(dict.fromkeys(c["variant"] for c in cases))
            reasons: dict[str, list[str]] = {}
            rows = []
            for var in variants:
                cells, ran = [], set()
                for val in values:
                    c = next((c for c in cases if c["variant"] == var and c[axis] == val), None)
                    if c is None:
                        cells.append("")
                    elif "median_s" in c:
                        ran.add(val)
                        cell = f"{C.fmt_s(c['median_s'])} · {C.fmt_bytes(c.get('temp_bytes'))}"
                        if axis == "K":
                            cell += f" · {c['network_steps_per_s'] / 1e6:.1f} M/s"
                        cells.append(cell)
                    else:
                        why = c.get("skipped", c.get("error", "did not run"))
                        reasons.setdefault(var, []).append(why)
                        cells.append("—")
                # A variant measured only at the base point belongs to another axis's table.
                if ran - {base[axis]}:
                    rows.append([var] + cells)
                else:
                    reasons.pop(var, None)
            if not rows:
                continue
            cell = "time · temp" + (" · network-steps/s" if axis == "K" else "")
            lines += [
                f"**Per {what}, along {axis}** ({fixed}; cells: {cell})",
                "",
                table(["variant"] + [f"{axis} = {_num(v)}" for v in values], rows),
                "",
            ]
            if reasons:
                lines += ["—: not run. " + _why(reasons) + ".", ""]
    if compile_s:
        lines += [
            f"Compile times of these cases: {C.fmt_s(min(compile_s))} to "
            f"{C.fmt_s(max(compile_s))} (median "
            f"{C.fmt_s(sorted(compile_s)[len(compile_s) // 2])}).",
            "",
        ]
    if r.get("rss"):
        rows = [
            [
                c["variant"],
                _num(c["Q"]),
                c["K"],
                C.fmt_bytes(c.get("peak_rss")),
                C.fmt_bytes(c.get("peak_rss_increase")),
                C.fmt_bytes(c.get("temp_bytes")),
            ]
            for c in r["rss"]
            if "error" not in c and "skipped" not in c
        ]
        lines += [
            f"**Peak RSS** (m = {base['m']}; a fresh process per case; increase = peak − RSS "
            "after imports, includes compilation):",
            "",
            table(["gradient", "Q", "K", "peak RSS", "increase", "XLA temp"], rows),
            "",
        ]
    lines += ["![rtrl_vs_bptt](rtrl_vs_bptt.png)" if not r["quick"] else "", ""]
    return "\n".join(lines)


def collapse_constant_columns(md: str) -> str:
    """In every Markdown table of `md` with at least three rows, a column (other than the first)
    with the same value in every row is removed and stated once above the table: "All rows:
    samples Q = 1000." (so each table states its fixed axes once)."""
    lines, out, i = md.split("\n"), [], 0
    is_row = lambda s: s.startswith("|") and s.endswith("|")
    while i < len(lines):
        if not (is_row(lines[i]) and i + 1 < len(lines) and set(lines[i + 1]) <= set("|-: ")):
            out.append(lines[i])
            i += 1
            continue
        j = i + 2
        while j < len(lines) and is_row(lines[j]):
            j += 1
        cells = [[c.strip() for c in s.strip("|").split("|")] for s in lines[i:j]]
        header, body = cells[0], cells[2:]
        keep = list(range(len(header)))
        fixed = []
        if len(body) >= 3 and all(len(b) == len(header) for b in body):
            for k in range(1, len(header)):
                vals = {b[k] for b in body}
                if len(vals) == 1:
                    keep.remove(k)
                    if vals != {""}:
                        fixed.append(f"{header[k]} = {vals.pop()}")
        if fixed:
            out += ["All rows: " + "; ".join(fixed) + ".", ""]
        for n, c in enumerate(cells):
            if n == 1:
                out.append("|" + "---|" * len(keep))
            else:
                out.append("| " + " | ".join(c[k] for k in keep) + " |")
        i = j
    return "\n".join(out)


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


def title(name: str) -> str:
    return TITLES.get(name) or hook(name, "TITLE") or f"`{name}.py`"


def section(name: str, r: dict) -> str:
    if name in RENDER:
        return RENDER[name](r)
    fn = hook(name, "markdown")
    if fn is not None:
        try:
            return collapse_constant_columns(fn(r))
        except Exception as err:  # noqa: BLE001 - fall back to the generic table
            print(f"   {name}.markdown failed: {err!r}")
    return collapse_constant_columns(section_generic(name, r))


# ---------------------------------------------------------------- generated blocks of the docs


def block_plant(r: dict) -> str:
    rows = {(q["simulator"], q["batch"]): q["robot_samples_per_s"] for q in r["rows"]}
    sims = list(dict.fromkeys(s for s, _ in rows))
    batches = sorted({b for _, b in rows})
    body = [[s] + [f"{rows[(s, b)]:.3g}" if (s, b) in rows else "—" for b in batches] for s in sims]
    ratios = ", ".join(
        f"{v:.0f}× at B = {k}" for k, v in r["ratio_jaxdrn_no_Mu_over_mujoco"].items()
    )
    env = r["environment"]
    return "\n".join(
        [
            f"Robot-samples per second, `jit(vmap(simulate))` over B robots (payload variants), "
            f"{r['dt'] * 1e3:.0f} ms samples × {r['substeps']} RK4 substeps, P servo (kd = 0), "
            f"{env['precision']}, {env['cpu_model']} ({env['cpu_cores']} cores), jax {env['jax']}; "
            f"MuJoCo {env.get('mujoco')} steps the same model (RK4, `mj_step` from Python, robots "
            "one after another, so its rate does not grow with B):",
            "",
            table(["simulator"] + [f"B = {b}" for b in batches], body),
            "",
            f"jaxdrn over MuJoCo on the same model without M_u: {ratios}; the two trajectories "
            f"agree to {r['max_abs_theta_difference_rad']:.1g} rad. (`benchmarks/plant.py`, "
            f"run {env['date_utc'][:10]}.)",
        ]
    )


def block_scaling(r: dict, rb: dict | None) -> str:
    env = r["environment"]
    body = []
    for q in r["rows"]:
        if "error" in q:
            body.append([q.get("devices", "?"), f"error: {q['error']}", "", ""])
            continue
        a, base = q["adam"], r["rows"][0]["adam"]
        body.append(
            [
                q["devices"],
                f"{a['steps_per_s']:.3g}",
                f"{a['steps_per_s'] / base['steps_per_s']:.2f}×",
                f"{a['cpu_s_per_wall_s']:.2f}",
            ]
        )
    epochs = r["rows"][0].get("adam", {}).get("epochs")
    text = [
        f'`fit_ensemble(mesh="auto")`, K = {r["K"]} DRNs (m = {r["hidden"]}), Q = {r["Q"]}, '
        f"{epochs} Adam epochs per call, {env['precision']}, {env['cpu_model']} "
        f"({env['cpu_cores']} cores), one fresh process per device count; 2 devices are the 2 real "
        "cores, 4 are forced host devices on the same 2 cores:",
        "",
        table(["host devices", "network-steps/s", "vs 1 device", "CPU s per wall s"], body),
    ]
    if rb:
        s = rb["summary"]
        one, two = (
            s.get("rtrl_ensemble_throughput_K4096"),
            s.get("rtrl_ensemble_2dev_throughput_K4096"),
        )
        if one and two:
            text += [
                "",
                f"The raw ensemble gradient: `ensemble_loss_and_grad` for K = 4096 (float64) runs "
                f"{one / 1e6:.1f} M network-steps/s on one device and {two / 1e6:.1f} M/s on two "
                f"host devices ({two / one:.2f}×; `benchmarks/rtrl_vs_bptt.py`, run "
                f"{rb['environment']['date_utc'][:10]}). Where the native lane kernel runs, one "
                "device already splits the members over the cores, so host devices add little.",
            ]
    text += ["", f"(`benchmarks/scaling.py`, run {env['date_utc'][:10]}.)"]
    return "\n".join(text)


def blocks(res: dict) -> dict[str, str]:
    """Every generated block, by name, rendered from the result files."""
    out = {}
    rows = headline(res)
    if rows:
        sources = [
            res[n]["environment"]
            for n in ("peers", "rtrl_vs_bptt", "training", "online", "limits", "identify")
            if n in res
        ]
        dates = sorted({e["date_utc"][:10] for e in sources})
        # The runs behind one table can come from different machines (each session gets its
        # own); a ratio is only ever taken within one run, but the reader should see which CPUs.
        machines = ", ".join(
            dict.fromkeys(f"{e['cpu_model']} ({e['cpu_cores']} cores)" for e in sources)
        )
        env = next(iter(res.values()))["environment"]
        out["headline"] = "\n".join(
            [
                headline_table(rows, detail=False),
                "",
                f"{env['precision']}, {machines}, jax "
                f"{env['jax']}; runs of {', '.join(dates)}; generated from "
                "`benchmarks/results/*.json` by `benchmarks/run_all.py`.",
            ]
        )
    if "plant" in res and not res["plant"].get("skipped"):
        out["plant-speed"] = block_plant(res["plant"])
    if "scaling" in res and not res["scaling"].get("skipped"):
        out["scaling"] = block_scaling(res["scaling"], res.get("rtrl_vs_bptt"))
    for name, r in res.items():
        fn = hook(name, "blocks")
        if fn is not None and not r.get("skipped"):
            out.update(fn(r))
    return out


# A marker is a line of its own (so that one quoted in the text is not one).
BLOCK = re.compile(
    r"^(?P<begin><!-- BEGIN generated: (?P<name>[\w-]+)[^>]*-->)$(?P<body>.*?)"
    r"^(?P<end><!-- END generated: (?P=name) -->)$",
    re.S | re.M,
)


def doc_files() -> list[Path]:
    return sorted({p for pattern in DOC_FILES for p in ROOT.glob(pattern)})


def fill_blocks(text: str, rendered: dict[str, str]) -> str:
    """`text` with every generated block replaced by its rendering (unknown names: ValueError)."""

    def sub(m):
        name = m["name"]
        if name not in rendered:
            raise ValueError(f"generated block {name!r} has no renderer or no result file")
        # Blank lines around the body, so that Markdown does not read it as part of the comments.
        return m["begin"] + "\n\n" + rendered[name].strip("\n") + "\n\n" + m["end"]

    return BLOCK.sub(sub, text)


def update_docs(rendered: dict[str, str]) -> list[Path]:
    changed = []
    for p in doc_files():
        old = p.read_text()
        new = fill_blocks(old, rendered)
        if new != old:
            p.write_text(new)
            changed.append(p)
    for p in changed:
        print(f"updated generated blocks in {p.relative_to(ROOT)}")
    return changed


# ---------------------------------------------------------------- the report


def report(names: list[str], quick: bool, runs: list[dict]) -> Path:
    res = load_all(names, quick)
    live = measured(res)
    env = next((r["environment"] for r in live.values()), C.environment())
    parts = [
        "# Benchmark results"
        + (" (quick smoke run — tiny sizes, not the results)" if quick else ""),
        "",
        f"Generated by `python benchmarks/run_all.py{' --quick' if quick else ''}` from "
        "`results/*.json`. Regenerate with the `bench` extra installed (see `README.md` here); "
        "`--report-only` rewrites this file and the docs' generated blocks without running "
        "anything.",
        "",
        "**Machine:** " + f"{env['cpu_model']}, {env['cpu_cores']} cores; {env['platform']}; "
        f"Python {env['python']}; jax {env['jax']} / jaxlib {env['jaxlib']} "
        f"({env['jax_backend']}); "
        f"numpy {env['numpy']}; equinox {env.get('equinox')}; torch {env.get('torch')}; pyrenn "
        f"{env.get('pyrenn')}; mujoco {env.get('mujoco')}; precision **{env['precision']}**; "
        f"thread env {json.dumps({k: v for k, v in env['env'].items() if v})}.",
        "",
        "**Caveat:** absolute times on a 2-core machine are noisy (we saw ±50% between identical "
        "runs while other jobs shared it); ratios are measured in the same process, back to back, "
        "and are more trustworthy than absolute numbers. Each number is a median over repeats "
        "after compilation, every call ending in `jax.block_until_ready`; compilation is timed "
        "separately. Each section says when its script ran.",
        "",
        "## Headline: the performance targets",
        "",
        headline_table(headline(live), detail=True),
        "",
    ]
    for name, r in live.items():
        parts += [
            f"## {title(name)}",
            "",
            f"_Run {r['environment']['date_utc']}._",
            "",
            section(name, r).rstrip() + "\n",
        ]
    missing = [
        f"`{n}.py`: no result file (see results/logs/{n}.log)" for n in names if n not in res
    ]
    missing += [f"`{n}.py`: {r['skipped']}" for n, r in res.items() if r.get("skipped")]
    if missing:
        parts += ["## Not run here", ""] + [f"- {m}" for m in missing] + [""]
    if runs:
        parts += [
            "## Script runs of the last `run_all.py` invocation",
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
    if not quick:
        update_docs(blocks(live))
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run with tiny sizes")
    ap.add_argument("--only", nargs="*", default=(), help="script names (without .py) to run")
    ap.add_argument("--skip", nargs="*", default=(), help="script names to skip")
    ap.add_argument(
        "--extra", nargs="*", default=(), help="(kept for old command lines; every script runs)"
    )
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing; rewrite RESULTS.md and the docs' generated blocks from results/*.json",
    )
    args = ap.parse_args(argv)
    names = discover()
    if args.report_only:  # keep the record of the last real run
        runs = (load("run_all", args.quick) or {}).get("runs", [])
    else:
        runs = [run_script(s, args.quick) for s in select(names, args.only, args.skip)]
        C.write_json("run_all", {"quick": args.quick, "runs": runs})
    report(names, args.quick, runs)


if __name__ == "__main__":
    main()
