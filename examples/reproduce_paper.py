"""Reproduce the paper's identification of the two-link robot (Section 4, Figs. 4-5, Tables 1-2).

    python examples/reproduce_paper.py [--out DIR] [--quick] [--seeds N | --seed S]
                                       [--method lm|adam|gd] [--gradient rtrl|bptt]
                                       [--members K] [--epochs N] [--no-paper-config] [--docs]
                                       [--hidden M] [--design D] [--training closed|open-closed]
                                       [--regularisation none|bayes|LAM] [--committee C]
                                       [--selection CLASSES|none] [--warm-epochs N]
                                       [--rank stopping|worst-gap|mean-gap]
                                       [--early-stop stopping|all] ...

What it does (docs/reproducing.md explains every step and docs/reading-the-paper.md every reading):
1. the default robot with the uncertainty M_u of eq. (8) (time-varying payload, Coulomb friction,
   external disturbance) under the default joint servo (`PServo`: kd = 0, a P servo);
2. per seed, records from disjoint time windows (each preceded by its own settling time): a
   training block of 1000 observations (commands within +-10 V, angles within +-1.57 rad), a
   stopping record and (for the default) one selection record per input class, for validation
   stopping and model selection, and one validation record per input class (APRBS, random
   steps, multisine, chirp) that training and selection never see;
3. jaxdrn's configuration (the default, its best) and the paper's (m = 10, the delays of eq. 11,
   one SISO network per joint, APRBS training block), each an ensemble of random initialisations
   trained by Levenberg-Marquardt on exact RTRL Jacobians (the default after an open-loop,
   series-parallel warm start), one member per joint chosen: the default's by its mean gap to
   the reference over the stopping and selection records, the paper's by the stopping record
   (`--committee C` makes the default's model the mean run of its C best, `jd.committee_predict`);
4. baselines on the same records: a linear ARX model (orders chosen on the stopping record, least
   squares on the training block), and the reference FIT: the robot's deterministic part
   (`deterministic_part`: payload at its time average, no disturbance, friction kept) run with the
   same command, servo, start time and initial state, scored against the full plant;
5. the paper's Tables 1-2 networks as printed: their free-run behaviour (self-oscillation period,
   amplitude, input sensitivity) and their FIT on the same validation record;
6. DIR/metrics.json (with the "robustness" blocks over seeds), DIR/results.md, DIR/tables.md,
   figures in the layout of Figs. 4-5, and the trained models; `--docs` also writes the results
   table and figures into docs/.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import jax

# A script may choose its precision; the library never does. LM's normal equations want float64.
if "--float32" not in sys.argv:
    jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxdrn as jd  # noqa: E402

JOINTS = ("joint 1", "joint 2")
NETS = ("drn1", "drn2")  # DRN k identifies joint k (metrics.json keys; ARX and reference too)
# The trained networks see commands / 10 V and emit angles in units of 1.57 rad (scaling stored
# inside the model, so a saved model is self-contained); the paper's tables work in raw units.
INPUT_SCALING = (0.0, 10.0)
OUTPUT_SCALING = (0.0, 1.57)
# The validation input classes (metrics.json names) and the signal each one is.
CLASSES = {"aprbs": "aprbs", "steps": "random_steps", "multisine": "multisine", "chirp": "chirp"}
# A training-block class only: APRBS with stratified levels (see `stratified_aprbs`).
DESIGN_CLASSES = (*CLASSES, "saprbs", "swing", "slowswing", "slowswing1")
# Selection records may also be `swing` blocks (full-range jumps; never a validation class).
SELECTION_CLASSES = (*CLASSES, "swing")
# Which record holds each class: "validation" is the APRBS record (the paper's kind of input).
RECORD_OF = {"aprbs": "validation", "steps": "steps", "multisine": "multisine", "chirp": "chirp"}
VALIDATION_RECORDS = tuple(RECORD_OF.values())
# How the members are ranked (`rank_members`).
RANKS = ("stopping", "worst-gap", "mean-gap")
DT = 0.05  # the default sample time (not changed here: the plant is the default plant)
SETTLE = 100  # samples holding the home command before every record (dropped)
AMPLITUDE, HOLD_MIN, HOLD_MAX = 9.0, 5, 20  # make_dataset's defaults for every signal


@dataclasses.dataclass(frozen=True)
class Config:
    """What is identified and how: network size and delays, structure, training design.

    `structure` is "siso" (DRN k: command k in, angle k out, as the paper) or "miso" (DRN k:
    both commands in, angle k out). `design` lists (signal class, share) pairs: consecutive
    segments of the training block and of the stopping record, together n_train observations.
    """

    hidden: int
    input_delays: tuple[int, ...]
    feedback_delays: tuple[int, ...]
    structure: str
    design: tuple[tuple[str, float], ...]
    stopping_design: tuple[tuple[str, float], ...] | None = None  # None: the same as `design`
    # how it is trained: "closed" (free-run error from the first epoch, `fit_ensemble`) or
    # "open-closed" (series-parallel warm start, then free run, `fit_records`); regularisation
    # None, a weight decay lam or "bayes" (trainbr, `fit_records`); the model is a committee of
    # the `committee` members ranked best by `rank` (`jd.committee_predict`: the mean of their
    # own free runs; 1: the single best member, one DRN per joint as in the paper)
    training: str = "closed"
    warm_epochs: int = 30  # most epochs of the open-loop warm start ("open-closed")
    regularisation: float | str | None = None
    committee: int = 1
    # model selection: `selection` lists the classes of extra selection records (each its own
    # record and time window, never a validation record); `rank` orders the members by
    # "stopping" (free-run error on the stopping record), "worst-gap" (the worst FIT minus
    # that record's reference FIT over the stopping and selection records) or "mean-gap" (the
    # mean of those gaps); `early_stop`
    # "stopping" stops every phase on the stopping record, "all" on the stopping and selection
    # records together
    selection: tuple[str, ...] = ()
    rank: str = "stopping"
    early_stop: str = "stopping"
    members: int = 16  # random initialisations per DRN (the ensemble is trained at once)

    def stopping(self) -> tuple[tuple[str, float], ...]:
        return self.design if self.stopping_design is None else self.stopping_design

    def describe(self) -> str:
        text = lambda d: " + ".join(f"{c} {share:.0%}" for c, share in d)
        extra = "" if self.training == "closed" else f", {self.training} training"
        if self.training == "open-closed":
            extra += f" (at most {self.warm_epochs} open-loop epochs)"
        if self.regularisation is not None:
            extra += f", regularisation {self.regularisation}"
        if self.committee > 1:
            extra += (
                f", a committee of the {self.committee} DRNs ranked best per joint (the mean of "
                "their free runs)"
            )
        if self.selection:
            extra += f", selection records {' + '.join(self.selection)}"
        if self.rank != "stopping":
            extra += f", members ranked by their {self.rank[:-4]} gap to the reference"
        if self.early_stop != "stopping":
            extra += ", early stopping on the stopping and selection records"
        return (
            f"m = {self.hidden}, input delays {self.input_delays}, feedback delays "
            f"{self.feedback_delays}, {self.structure.upper()}, training block "
            f"{text(self.design)}, stopping record {text(self.stopping())}{extra}"
        )


PAPER = Config(10, (0, 1), (1, 2), "siso", (("aprbs", 1.0),))
# jaxdrn's best found (docs/reproducing.md lists the variants tried): the open-loop warm start
# brings every member near the plant's one-step map before the free-run phase, where LM from a
# random start often settles in a poorer minimum of the free-run error (with 30 warm-start epochs
# most members were still improving when the phase ended; the closed-loop phase rarely improves
# the hold-out error of the best members, so the warm start is most of their training);
# stratified APRBS levels cover the command range evenly in every block, and the swing part adds
# the full-range jumps (saturated slews) that an APRBS block rarely holds (a swing with hold
# times twice as long, `slowswing`, reaches the extreme angles more often and helped joint 1,
# but over twelve design sets it met the targets no more often and had more seed-cells below
# -3: docs/reproducing.md, round 5; on joint 1's channel only, `slowswing1`, it met both targets
# on 4 of 7 fresh sets, as this block did: round 6); selection records of
# all four classes stop the training and rank the members by their mean gap to each record's
# reference FIT (no other ranking rule, nor three times as many ranking records, did better on
# fresh sets 130-154: round 7); the model per joint is the single best member (one DRN per joint,
# as in the paper): committees of the best 2-5 (`--committee`) were no better over 25 seeds;
# 64 members instead of 32 met both targets on 6 of 10 fresh sets (seeds 200-249) against 4, with
# 4 seed-cells below -3 of 400 against 7, never worse on a set (round 8)
BEST = Config(
    8,
    (0, 1),
    (1, 2),
    "siso",
    (("saprbs", 0.5), ("swing", 0.25), ("chirp", 0.25)),
    training="open-closed",
    warm_epochs=100,
    selection=tuple(CLASSES),
    rank="mean-gap",
    early_stop="all",
    members=64,
)


def parse_design(text: str) -> tuple[tuple[str, float], ...]:
    """Parse `aprbs:3+chirp:1` into `(("aprbs", 0.75), ("chirp", 0.25))`; no weight means 1."""
    parts = []
    for item in text.split("+"):
        cls, _, weight = item.partition(":")
        if cls not in DESIGN_CLASSES:
            raise ValueError(f"unknown class {cls!r}; choose from {list(DESIGN_CLASSES)}")
        w = float(weight) if weight else 1.0
        if not w > 0:
            raise ValueError(f"the weight of {cls!r} must be positive; got {weight!r}")
        parts.append((cls, w))
    total = sum(w for _, w in parts)
    return tuple((c, w / total) for c, w in parts)


def parse_delays(text: str) -> tuple[int, ...]:
    """Parse `0,1,2` into `(0, 1, 2)`."""
    try:
        delays = tuple(int(d) for d in text.split(","))
    except ValueError:
        raise ValueError(f"expected comma-separated integers; got {text!r}") from None
    if any(d < 0 for d in delays):
        raise ValueError(f"delays must be >= 0; got {text!r}")
    return delays


def parse_selection(text: str) -> tuple[str, ...]:
    """Parse `aprbs,chirp` into `("aprbs", "chirp")`; `none` gives no selection records."""
    if text == "none":
        return ()
    classes = tuple(text.split(","))
    bad = [c for c in classes if c not in SELECTION_CLASSES]
    if bad or len(set(classes)) != len(classes):
        raise ValueError(
            f"expected distinct classes from {list(SELECTION_CLASSES)} or none; got {text!r}"
        )
    return classes


def parse_regularisation(text: str | None) -> float | str | None:
    """`none`, `bayes` or a weight decay lam >= 0."""
    if text is None or text == "none":
        return None
    if text == "bayes":
        return text
    try:
        lam = float(text)
    except ValueError:
        raise ValueError(f"expected none, bayes or a number; got {text!r}") from None
    if not lam >= 0:
        raise ValueError(f"the weight decay must be >= 0; got {text!r}")
    return lam


def parse_args(argv=None) -> argparse.Namespace:
    """Command-line options (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out", help="output directory (default: out/)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (for tests)")
    p.add_argument("--seed", type=int, default=0, help="the seed of a single run (default 0)")
    p.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 (robustness)")
    p.add_argument("--first-seed", type=int, default=0, help="with --seeds: start at this seed")
    p.add_argument("--method", default="lm", choices=("lm", "adam", "gd"))
    p.add_argument("--gradient", default="rtrl", choices=("rtrl", "bptt"))
    p.add_argument(
        "--members", type=int, default=None, help="random initialisations per DRN of the default"
    )
    p.add_argument("--epochs", type=int, default=None, help="maximum training epochs")
    p.add_argument("--hidden", type=int, default=None, help="m of the default configuration")
    p.add_argument("--structure", choices=("siso", "miso"), default=None, help="of the default")
    p.add_argument(
        "--design", default=None, help="training block of the default, e.g. aprbs:3+chirp:1"
    )
    p.add_argument("--stopping-design", default=None, help="stopping record of the default")
    p.add_argument("--input-delays", default=None, help="of the default, e.g. 0,1")
    p.add_argument("--feedback-delays", default=None, help="of the default, e.g. 1,2")
    p.add_argument("--training", choices=("closed", "open-closed"), default=None)
    p.add_argument(
        "--warm-epochs", type=int, default=None, help="most open-loop epochs (open-closed)"
    )
    p.add_argument("--regularisation", default=None, help="of the default: none, bayes or lam")
    p.add_argument("--committee", type=int, default=None, help="members averaged (default's)")
    p.add_argument(
        "--selection", default=None, help="selection records of the default: classes or none"
    )
    p.add_argument("--rank", choices=RANKS, default=None, help="of the default")
    p.add_argument("--early-stop", choices=("stopping", "all"), default=None, help="of the default")
    p.add_argument("--n-train", type=int, default=1000, help="observations per record (paper 1000)")
    p.add_argument("--learning-rate", type=float, default=None, help="step size for adam/gd")
    p.add_argument("--no-paper-config", action="store_true", help="skip the paper's configuration")
    p.add_argument("--float32", action="store_true", help="train in float32 (default float64)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--docs", default=None, nargs="?", const="docs", help="also write into DOCS/")
    args = p.parse_args(argv)
    if args.members is None:
        args.members = 2 if args.quick else BEST.members
    if args.epochs is None:
        args.epochs = 4 if args.quick else 300
    if args.quick:
        args.n_train = min(args.n_train, 200)
    if args.learning_rate is None:
        args.learning_rate = 1e-2 if args.method == "adam" else 1e-4
    for name in ("members", "epochs", "n_train") + ("seeds",) * (args.seeds is not None):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.hidden is not None and args.hidden < 1:
        p.error("--hidden must be >= 1")
    if args.warm_epochs is not None and args.warm_epochs < 0:
        p.error("--warm-epochs must be >= 0")
    if args.committee is not None and not 1 <= args.committee <= args.members:
        p.error(f"--committee must be between 1 and --members ({args.members})")
    extra = {}
    for flag, parse, field in (
        ("input_delays", parse_delays, "input_delays"),
        ("feedback_delays", parse_delays, "feedback_delays"),
        ("regularisation", parse_regularisation, "regularisation"),
    ):
        if getattr(args, flag) is not None:
            try:
                extra[field] = parse(getattr(args, flag))
            except ValueError as err:
                p.error(f"--{flag.replace('_', '-')}: {err}")
    if "feedback_delays" in extra and 0 in extra["feedback_delays"]:
        p.error("--feedback-delays: a fed-back output needs a delay >= 1")
    if args.training is not None:
        extra["training"] = args.training
    if args.warm_epochs is not None:
        extra["warm_epochs"] = args.warm_epochs
    if args.selection is not None:
        try:
            extra["selection"] = parse_selection(args.selection)
        except ValueError as err:
            p.error(f"--selection: {err}")
    for flag in ("rank", "early_stop"):
        if getattr(args, flag) is not None:
            extra[flag] = getattr(args, flag)
    if args.committee is not None:
        extra["committee"] = args.committee
    try:
        design = parse_design(args.design) if args.design else BEST.design
    except ValueError as err:
        p.error(f"--design: {err}")
    try:
        stop = parse_design(args.stopping_design) if args.stopping_design else BEST.stopping_design
    except ValueError as err:
        p.error(f"--stopping-design: {err}")
    args.config = dataclasses.replace(
        BEST,
        hidden=args.hidden or BEST.hidden,
        structure=args.structure or BEST.structure,
        design=design,
        stopping_design=stop,
        members=args.members,
        # a smaller --members (e.g. --quick's 2) caps the default committee
        committee=extra.pop("committee", min(BEST.committee, args.members)),
        **extra,
    )
    # the paper's configuration keeps its ensemble of 16 (fewer with a smaller --members)
    args.paper_config = dataclasses.replace(PAPER, members=min(args.members, PAPER.members))
    if args.method != "lm" or args.gradient != "rtrl":
        if args.regularisation is not None or args.training == "open-closed":
            p.error("--training open-closed and --regularisation train with LM on RTRL only")
        if args.early_stop == "all":
            p.error("--early-stop all (several hold-out records) trains with LM on RTRL only")
        # the default's warm start and its several hold-out records are LM phases
        # (`fit_records`): another method trains closed loop on the stopping record only
        args.config = dataclasses.replace(args.config, training="closed", early_stop="stopping")
    if args.first_seed < 0 or (args.first_seed and args.seeds is None):
        p.error("--first-seed must be >= 0 and needs --seeds")
    if args.seeds is not None:
        args.seed_list = list(range(args.first_seed, args.first_seed + args.seeds))
    else:
        args.seed_list = [args.seed]
    return args


# --------------------------------------------------------------------------------------------
# Records


# Compiled once per (class, length): run op by op, every signal would compile each of its ops.
_make_signal = jax.jit(
    jd.make_signal,
    static_argnums=(0, 2),
    static_argnames=("dt", "amplitude", "hold_min", "hold_max"),
)
# A model called outside jit compiles its scan on every call (its weights are constants there).
_run = eqx.filter_jit(lambda model, u: model(u))
_run_members = eqx.filter_jit(lambda models, u: jax.vmap(lambda m: m(u))(models))


def _signal(cls: str, key, n: int):
    return _make_signal(
        CLASSES[cls], key, n, dt=DT, amplitude=AMPLITUDE, hold_min=HOLD_MIN, hold_max=HOLD_MAX
    )


# Drawn once per key at this length, whatever the level count (more levels than any block has).
MAX_LEVELS = 1024


@functools.partial(jax.jit, static_argnames="dtype")
def _level_bits(k_perm, k_off, dtype):
    sort_bits = jax.random.bits(jax.random.split(k_perm)[1], (MAX_LEVELS,), dtype=jnp.uint32)
    return sort_bits, jax.random.uniform(k_off, (MAX_LEVELS,), dtype=dtype)


def level_draws(k_perm, k_off, count: int, dtype):
    """`jax.random.permutation(k_perm, count)` and `jax.random.uniform(k_off, (count,), dtype)`,
    the same numbers, without a compile per count.

    Called op by op, both compile anew for every new `count`, and every block has its own level
    count: a few seconds per block on two cores, most of the records' time. For fewer than 1625
    elements the permutation is one shuffle round, the stable argsort of 32 random bits per
    element drawn from the second half of `split(k_perm)`; threefry's bits (partitionable, jax's
    default) and the uniform draws are the same for index i whatever the length drawn, so one
    compiled draw of MAX_LEVELS serves every count. Any other case falls back to jax.random.
    """
    if count > MAX_LEVELS or not jax.config.jax_threefry_partitionable:
        perm = jax.random.permutation(k_perm, count)
        return np.asarray(perm), np.asarray(jax.random.uniform(k_off, (count,), dtype=dtype))
    sort_bits, offset = (np.asarray(a) for a in _level_bits(k_perm, k_off, jnp.dtype(dtype)))
    return np.argsort(sort_bits[:count], kind="stable"), offset[:count]


def stratified_aprbs(key, n: int, swing: bool = False, hold_scale: int = 1):
    """An APRBS whose L levels per channel lie one in each of L equal bins of +-AMPLITUDE.

    The hold times are those of the library's APRBS for `key`; the levels are replaced by
    (perm(L) + uniform) / L, mapped onto [-AMPLITUDE, AMPLITUDE], in random order. Independent
    uniform levels leave, by chance, parts of the command range (and so of the servoed angle
    range, with its gravity sag and amplifier saturation) with few or no levels in a short
    block; stratified levels cover it evenly in every block.

    With `swing`, the levels alternate between the lower and the upper half of the range (each
    half in random order): an independent APRBS rarely jumps across the whole range, so the
    saturated full-range moves that such a jump causes are rare in a block; here about half of
    the jumps exceed the amplitude.

    `hold_scale` multiplies the APRBS hold times (HOLD_MIN..HOLD_MAX samples): the servoed arm
    needs more than the shortest holds to finish a full-range slew, so with short holds a swing
    block turns back before the arm reaches the extreme angles that other records visit.
    """
    u = np.array(
        _make_signal(
            "aprbs",
            key,
            n,
            dt=DT,
            amplitude=AMPLITUDE,
            hold_min=HOLD_MIN * hold_scale,
            hold_max=HOLD_MAX * hold_scale,
        )
    )
    for ch in range(u.shape[1]):
        new = np.r_[True, np.diff(u[:, ch]) != 0]  # where a level starts
        count = int(np.sum(new))
        k_perm, k_off = jax.random.split(jax.random.fold_in(key, 1 + ch))
        bins, offset = level_draws(k_perm, k_off, count, u.dtype)
        if swing:
            # bins 0..h-1 are the lower half: alternate a lower and an upper one, in their order
            h = count // 2
            low, high = bins[bins < h], bins[bins >= h]
            # an odd count: the upper half has one more bin and comes first
            first, second = (low, high) if len(low) == len(high) and bins[0] < h else (high, low)
            bins = np.empty(count, bins.dtype)
            bins[0::2], bins[1::2] = first, second
        levels = (bins + offset) / count * 2.0 * AMPLITUDE - AMPLITUDE
        u[:, ch] = levels[np.cumsum(new) - 1]
    return jnp.asarray(u)


def slow_joint1_swing(key, n: int):
    """A swing block whose joint 1 channel has the slow swing's hold times (`slowswing1`).

    Joint 1's channel is `slowswing`'s for `key`, joint 2's is `swing`'s: the slow, gravity-
    loaded joint 1 needs the longer holds to finish its full-range slews and reach the extreme
    angles, while joint 2 (fast, and where the longer holds cost accuracy) keeps the short ones.
    """
    slow = stratified_aprbs(key, n, swing=True, hold_scale=2)
    fast = stratified_aprbs(key, n, swing=True)
    return jnp.concatenate([slow[:, :1], fast[:, 1:]], axis=1)


def design_signal(design, key, n: int):
    """A command block of n samples: the design's segments, in order, of their shares of n."""
    keys = jax.random.split(key, len(design))
    cuts = np.round(n * np.cumsum([0.0] + [w for _, w in design])).astype(int)
    spans = zip(design, keys, cuts[:-1], cuts[1:], strict=True)
    part = lambda c, k, m: (
        slow_joint1_swing(k, m)
        if c == "slowswing1"
        else stratified_aprbs(
            k, m, swing=c in ("swing", "slowswing"), hold_scale=1 + (c == "slowswing")
        )
        if c in ("saprbs", "swing", "slowswing")
        else _signal(c, k, m)
    )
    return jnp.concatenate([part(c, k, int(b - a)) for (c, _), k, a, b in spans if b > a])


def _suffix(tag: str) -> str:
    return "" if tag == "default" else f"_{tag}"


def selection_names(cfg: Config, tag: str) -> list[str]:
    """The selection records of one configuration (one per class of `cfg.selection`)."""
    return [f"select_{c}{_suffix(tag)}" for c in cfg.selection]


def record_names(configs) -> list[str]:
    """Every record one seed needs, in the order of its time windows."""
    names = []
    for tag, cfg in configs:
        names += [f"train{_suffix(tag)}", f"stopping{_suffix(tag)}", *selection_names(cfg, tag)]
    return names + list(VALIDATION_RECORDS)


def make_records(robot, servo, configs, seed: int, n: int, coupling: bool = False) -> dict:
    """Simulate every record of one seed, each in its own time window.

    Window w of seed s starts at t0 = SETTLE dt + (s W + w) (n + SETTLE) dt (W windows per seed):
    records never overlap in time, within or across seeds, settling included. Each record holds
    the home command for SETTLE samples, then its command; its initial state is the state after
    settling. Every record but the training blocks also gets the reference output (the
    deterministic part, same command, servo, start time and initial state).
    """
    names = record_names(configs)
    det = jd.deterministic_part(robot)
    home = jnp.broadcast_to(jd.home_command(robot, servo), (SETTLE, 2))
    key = jax.random.key(seed)
    designs, classes = {}, {r: c for c, r in RECORD_OF.items()}
    for tag, cfg in configs:
        designs[f"train{_suffix(tag)}"] = cfg.design
        designs[f"stopping{_suffix(tag)}"] = cfg.stopping()
        classes.update(zip(selection_names(cfg, tag), cfg.selection, strict=True))
    out = {}
    for w, name in enumerate(names):
        k = jax.random.fold_in(key, w)
        cls = classes.get(name)
        if cls in CLASSES:
            u = _signal(cls, k, n)
        else:  # a training-block class as a selection record, or a training/stopping design
            u = design_signal(((cls, 1.0),) if cls else designs[name], k, n)
        t0 = SETTLE * DT + (seed * len(names) + w) * (n + SETTLE) * DT
        tr = jd.simulate(
            robot,
            jnp.concatenate([home, u.astype(home.dtype)]),
            dt=DT,
            servo=servo,
            t0=t0 - SETTLE * DT,
        )
        x0 = jnp.concatenate([tr.theta[SETTLE - 1], tr.dtheta[SETTLE - 1]])
        rec = {"u": np.asarray(u), "y": np.asarray(tr.theta[SETTLE:]), "t0": t0, "n": n}
        rec["voltage"] = np.asarray(tr.voltage[SETTLE:])
        if not name.startswith("train"):
            ref = jd.simulate(det, u, dt=DT, servo=servo, x0=x0, t0=t0)
            rec["reference"] = np.asarray(ref.theta)
            if coupling and name in VALIDATION_RECORDS:
                # the reference with the other joint's command held at home: what joint k's
                # angle owes to the other joint's motion (the coupling a SISO DRN cannot see)
                alone = []
                for j in (0, 1):
                    u_j = u.at[:, 1 - j].set(home[0, 1 - j].astype(u.dtype))
                    tr_j = jd.simulate(det, u_j, dt=DT, servo=servo, x0=x0, t0=t0)
                    alone.append(np.asarray(tr_j.theta[:, j]))
                rec["reference_own_command"] = np.stack(alone, 1)
        rec["class"] = cls or " + ".join(f"{c} {w:.0%}" for c, w in designs[name])
        out[name] = rec
    return out


def data_report(records, robot) -> dict:
    """Range checks of the records: peak |theta|, samples beyond 1.57 rad, voltage saturation."""
    peak = max(float(np.max(np.abs(r["y"]))) for r in records.values())
    beyond = {k: int(np.sum(np.abs(r["y"]) > 1.57)) for k, r in records.items()}
    u_max = float(np.max(np.asarray(robot.motors.u_max)))
    sat = float(
        np.mean(
            np.concatenate([np.abs(r["voltage"]).ravel() for r in records.values()])
            >= 0.999 * u_max
        )
    )
    return {"max_abs_theta": peak, "samples_beyond_1.57": beyond, "saturated_fraction": sat}


# --------------------------------------------------------------------------------------------
# Models


def _inputs(cfg: Config, u, j: int):
    return u[:, j] if cfg.structure == "siso" else u


def optimiser(args):
    """Levenberg-Marquardt with trainlm's defaults, or the optax optimiser of --method."""
    import optax

    if args.method == "lm":
        return jd.LevenbergMarquardt()
    return (
        optax.adam(args.learning_rate) if args.method == "adam" else optax.sgd(args.learning_rate)
    )


def train_config(args, cfg: Config, recs, tag: str, key):
    """Train DRN 1 and DRN 2 of one configuration; each the best of an ensemble by stopping."""
    tr, st = recs[f"train{_suffix(tag)}"], recs[f"stopping{_suffix(tag)}"]
    # the records that rank the members (and, with early_stop="all", stop the training)
    ranking = [st] + [recs[r] for r in selection_names(cfg, tag)]
    gap_records = [f"stopping{_suffix(tag)}", *selection_names(cfg, tag), *VALIDATION_RECORDS]
    holdout = ranking if cfg.early_stop == "all" else [st]
    nets, info = {}, {}
    for j, name in enumerate(NETS):
        models = jd.init_ensemble(
            jax.random.split(jax.random.fold_in(key, j), cfg.members),
            cfg.hidden,
            n_in=1 if cfg.structure == "siso" else 2,
            n_out=1,
            input_delays=cfg.input_delays,
            feedback_delays=cfg.feedback_delays,
            input_scaling=INPUT_SCALING,
            output_scaling=OUTPUT_SCALING,
            dtype=jnp.float32 if args.float32 else None,
        )
        t0 = time.perf_counter()
        u_tr, u_st = _inputs(cfg, tr["u"], j), _inputs(cfg, st["u"], j)
        if cfg.training == "closed" and cfg.regularisation is None and len(holdout) == 1:
            res = jd.fit_ensemble(
                models,
                u_tr,
                tr["y"][:, j],
                validation=(u_st, st["y"][:, j]),
                optimiser=optimiser(args),
                gradient=args.gradient,
                stopping=jd.Stopping(epochs=args.epochs),  # trainlm's rules: 6 validation failures
            )
            members, extra = res.models, {"diverged": int(np.sum(res.diverged))}
            stop_reasons, best_epoch = res.stop_reasons, res.best_epoch
        else:
            res = jd.fit_records(
                models,
                jd.IOData(u_tr, tr["y"][:, j], DT),
                [jd.IOData(_inputs(cfg, r["u"], j), r["y"][:, j], DT) for r in holdout],
                training=cfg.training,
                regularisation=cfg.regularisation,
                epochs=args.epochs,
                warm_start_epochs=min(cfg.warm_epochs, args.epochs),
                max_fail=6,  # trainlm's rule, as above
            )
            members, extra = res.models, {"decay": np.asarray(res.decay).tolist()}
            stop_reasons, best_epoch = res.stop_reasons, res.best_epoch
        crit = rank_members(cfg, members, ranking, j)
        order = np.argsort(crit, kind="stable")
        chosen = order[: cfg.committee]
        nets[name] = jax.tree_util.tree_map(lambda a, c=chosen: a[c], members)
        info[name] = {
            "train_s": time.perf_counter() - t0,
            "members": cfg.members,
            "best": int(order[0]),
            "committee": [int(i) for i in chosen],
            "best_epoch": int(best_epoch[order[0]]),
            "rank_criterion": cfg.rank,
            "rank_values": [float(v) for v in crit],
            # every member's FIT - reference FIT on every scored record: shows whether a poor
            # validation score is the chosen member's (selection) or every member's (training)
            "member_gaps": {
                r: [float(g) for g in member_gaps(cfg, members, recs[r], j)] for r in gap_records
            },
            # the chosen model's (a committee's mean run) FIT - reference FIT on the same records
            "committee_gaps": {
                r: float(committee_gap(cfg, nets[name], recs[r], j)) for r in gap_records
            },
            "stop_reasons": [str(r) for r in stop_reasons],
            **extra,
        }
    return nets, info


def _fit_pct(y, c):
    """FIT % of each row of c against y (eq. of `jd.metrics`, vectorised over members)."""
    return 100.0 * (1.0 - np.linalg.norm(c - y, axis=-1) / np.linalg.norm(y - np.mean(y)))


def rank_members(cfg: Config, members, ranking, j: int) -> np.ndarray:
    """Each member's ranking criterion on joint j, lower is better (non-finite runs last).

    "stopping": the free-run mean squared error on the stopping record (`ranking[0]`).
    "worst-gap": minus the worst (FIT - reference FIT) over the ranking records, so that a member
    is judged by the record it does worst on relative to what that record allows.
    "mean-gap": minus the mean of those gaps over the ranking records.
    """
    if cfg.rank == "stopping":
        runs, y = _member_runs(cfg, members, ranking[0], j), ranking[0]["y"][:, j]
        crit = np.mean((runs - y[None]) ** 2, axis=1)
    else:
        gaps = np.array([member_gaps(cfg, members, r, j) for r in ranking])
        crit = -(np.min(gaps, axis=0) if cfg.rank == "worst-gap" else np.mean(gaps, axis=0))
    return np.where(np.isfinite(crit), crit, np.inf)


def _member_runs(cfg: Config, members, rec, j: int) -> np.ndarray:
    runs = np.asarray(_run_members(members, jnp.asarray(_inputs(cfg, rec["u"], j))))
    return runs.reshape(runs.shape[0], -1)


def member_gaps(cfg: Config, members, rec, j: int) -> np.ndarray:
    """Each member's free-run FIT minus the record's reference FIT, joint j (per member)."""
    y = rec["y"][:, j]
    return _fit_pct(y, _member_runs(cfg, members, rec, j)) - _fit_pct(y, rec["reference"][:, j])


def committee_gap(cfg: Config, net, rec, j: int) -> float:
    """The FIT of a committee's mean free run minus the record's reference FIT, joint j."""
    y, u = rec["y"][:, j], jnp.asarray(_inputs(cfg, rec["u"], j))
    c = np.asarray(jd.committee_predict(net, u)).reshape(-1)
    return float(_fit_pct(y, c) - _fit_pct(y, rec["reference"][:, j]))


def best_member(net):
    """The first (best) member of a committee: a single DRN."""
    return jax.tree_util.tree_map(lambda a: a[0], net)


def predict_config(cfg: Config, nets, u) -> np.ndarray:
    """Free-run outputs of DRN 1 and DRN 2, each its committee's mean run, stacked as (Q, 2)."""
    cols = [
        np.asarray(jd.committee_predict(nets[n], jnp.asarray(_inputs(cfg, u, j)))).reshape(-1)
        for j, n in enumerate(NETS)
    ]
    return np.stack(cols, 1)


def fit_arx(recs, tag: str):
    """The ARX baseline per joint (as DRN k): orders by free-run FIT on the stopping record.

    Least squares on the training block, with a constant term: the servo's gravity sag gives
    joint 1 an offset that a model without one cannot follow (its FIT drops far below 50 %).
    """
    tr, st = recs[f"train{_suffix(tag)}"], recs[f"stopping{_suffix(tag)}"]
    models, orders = [], {}
    for j, n in enumerate(NETS):
        model, scores = jd.choose_arx(
            tr["u"][:, j], tr["y"][:, j], st["u"][:, j], st["y"][:, j], intercept=True
        )
        models.append(model)
        orders[n] = {"na": model.na, "nb": model.nb, "nk": model.nk}
    simulate = lambda u: np.stack(
        [np.asarray(m.simulate(u[:, j])) for j, m in enumerate(models)], 1
    )
    return simulate, orders


def score(y, c) -> dict:
    """FIT%, NRMSE, RMSE per joint of outputs c against the plant's y."""
    m = jd.metrics(y, c)
    return {k: [float(v) for v in np.asarray(m[k])] for k in ("fit", "nrmse", "rmse")}


def per_net(scores_by_record: dict) -> dict:
    """{record: {fit: [j1, j2], ...}} -> {"drn1": {record: {fit: j1, ...}}, "drn2": ...}."""
    return {
        n: {r: {k: v[j] for k, v in s.items()} for r, s in scores_by_record.items()}
        for j, n in enumerate(NETS)
    }


# --------------------------------------------------------------------------------------------
# The paper's tables


def _period(c: np.ndarray, max_period: int = 50) -> int | None:
    tol = 1e-6 * max(1.0, float(np.ptp(c)))
    return next((k for k in range(1, max_period + 1) if np.max(np.abs(c[k:] - c[:-k])) < tol), None)


@eqx.filter_jit
def _constant_runs(net, levels):
    return jax.vmap(lambda p: net(jnp.full(2000, p)))(levels)


def paper_tables(val) -> dict:
    """What the printed Tables 1-2 do: free run for constant inputs, and on the validation record.

    For each constant input p in [-10, 10] V (81 levels) the network runs 2000 steps from zero
    initial conditions; the last 200 samples give the period of the steady state (None when it
    does not repeat within 50 samples: not periodic), its half peak-to-peak amplitude and mean.
    On the validation record: FIT against the plant, and the correlation of the output with the
    input. A period-2 steady state for every constant input is a self-oscillating network; an
    affine scaling of the input only selects other constant levels inside this range, and one of
    the output only rescales the oscillation, so no scaling makes it track the plant.
    """
    out = {}
    levels = np.linspace(-10.0, 10.0, 81)
    for which, j in ((1, 0), (2, 1)):
        net = jd.paper_drn(which)
        runs = np.asarray(_constant_runs(net, jnp.asarray(levels)))[:, -200:]
        periods = [_period(c) for c in runs]
        amps = [float(np.ptp(c) / 2) for c in runs]
        means = [float(np.mean(c)) for c in runs]
        c = np.asarray(_run(net, val["u"][:, j]))
        finite = bool(np.all(np.isfinite(c)))
        m = jd.metrics(val["y"][:, j], c) if finite else None
        slope = float(np.polyfit(levels, means, 1)[0])
        out[f"drn{which}"] = {
            "joint": j + 1,
            "constant_input_periods": sorted({p for p in periods if p is not None}),
            "non_periodic_levels": int(sum(p is None for p in periods)),
            "amplitude_range": [min(amps), max(amps)],
            "mean_range": [min(means), max(means)],
            "mean_output_slope_per_volt": slope,
            "validation_corr_with_input": float(np.corrcoef(c, val["u"][:, j])[0, 1]),
            "validation_fit": float(m["fit"][0]) if finite else None,
            "validation_output_range": [float(np.min(c)), float(np.max(c))],
        }
    return out


# --------------------------------------------------------------------------------------------
# Summaries


def robustness(per_seed: list, key: str) -> dict:
    """{"drn1": {class: {"fit": [...], "mean", "std", "reference": [...], ...}}, "drn2": ...}."""
    out = {}
    for j, n in enumerate(NETS):
        out[n] = {}
        for cls, rec in RECORD_OF.items():
            fit = [s[key][rec]["fit"][j] for s in per_seed]
            ref = [s["reference"][rec]["fit"][j] for s in per_seed]
            gap = [a - b for a, b in zip(fit, ref, strict=True)]
            out[n][cls] = {
                "fit": fit,
                "mean": float(np.mean(fit)),
                # one seed has no spread: null, not a 0.0 that would read as "no variation"
                "std": float(np.std(fit, ddof=1)) if len(fit) > 1 else None,
                "reference": ref,
                "reference_mean": float(np.mean(ref)),
                "mean_minus_reference": float(np.mean(fit) - np.mean(ref)),
                "worst_seed_minus_reference": float(min(gap)),
            }
    return out


def targets(block: dict) -> dict:
    """The issue's targets: mean within 1.5 points of the mean reference, every seed within 3."""
    ok_mean = all(e["mean_minus_reference"] >= -1.5 for n in NETS for e in block[n].values())
    ok_worst = all(e["worst_seed_minus_reference"] >= -3.0 for n in NETS for e in block[n].values())
    worst = min(
        ((n, c, e["mean_minus_reference"]) for n in NETS for c, e in block[n].items()),
        key=lambda t: t[2],
    )
    lowest = min(((n, c, e["mean"]) for n in NETS for c, e in block[n].items()), key=lambda t: t[2])
    return {
        "mean_within_1.5_of_reference": ok_mean,
        "every_seed_within_3_of_reference": ok_worst,
        "largest_gap": {"net": worst[0], "class": worst[1], "mean_minus_reference": worst[2]},
        "lowest_mean_fit": {"net": lowest[0], "class": lowest[1], "mean": lowest[2]},
    }


def selection_check(results: dict) -> dict:
    """Selection or training? Per joint and class, over seeds, three mean gaps to the reference.

    "chosen": the default model's; "best_member": each ensemble's best member on that validation
    record (a bound that no choice of one member on other records can pass: it looks at the
    record itself; a committee, the mean of several members' runs, can pass it);
    "median_member": the ensemble's median member. A cell where the bound is also short of the
    targets needs better training or excitation; one where only "chosen" is, better selection.
    """
    out = {}
    for n in NETS:
        out[n] = {}
        for cls, rec in RECORD_OF.items():
            gaps = [np.asarray(e["ensemble_default"][n]["member_gaps"][rec]) for e in results]
            out[n][cls] = {
                "best_member": float(np.mean([np.max(g) for g in gaps])),
                "median_member": float(np.mean([np.median(g) for g in gaps])),
                "best_member_worst_seed": float(np.min([np.max(g) for g in gaps])),
            }
    return out


def _ms(e: dict) -> str:
    if e["std"] is None:  # a single seed
        return f"{e['mean']:.1f}"
    return f"{e['mean']:.1f} ± {e['std']:.1f}"


def results_markdown(results: dict) -> str:
    """results.md: mean ± std over seeds per input class, beside ARX and the reference FIT."""
    seeds = results["settings"]["seeds"]
    blocks = [("jaxdrn (default)", "robustness")]
    if "robustness_paper" in results:
        blocks.append(("paper's configuration", "robustness_paper"))
    blocks += [("ARX (default block)", "robustness_arx")]
    if "robustness_arx_paper" in results:
        blocks.append(("ARX (APRBS block)", "robustness_arx_paper"))
    s = results["settings"]
    lines = [
        f"Validation FIT % over seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} seed(s)): "
        "mean ± std (sample std over seeds), on records that training and selection never saw.",
        "The reference FIT is the plant's deterministic part on the same record (the practical "
        "limit of a model driven by the command alone).",
        "",
        f"- jaxdrn (default): {s['configs']['default']}",
    ]
    if "paper" in s["configs"]:
        lines.append(f"- paper's configuration: {s['configs']['paper']}")
    lines += [
        "- ARX: one per joint (command k in, angle k out) with a constant term, orders (na, nb, "
        "nk) chosen on the stopping record, least squares on the training block (first seed, "
        "default block: "
        + ", ".join(
            f"{JOINTS[j]} {tuple(s['arx']['default'][n].values())}" for j, n in enumerate(NETS)
        )
        + ")",
        "",
        "| model | joint | " + " | ".join(CLASSES) + " |",
        "|---|---|" + "---:|" * len(CLASSES),
    ]
    for j, n in enumerate(NETS):
        for label, key in blocks:
            cells = [_ms(results[key][n][c]) for c in CLASSES]
            lines.append(f"| {label} | {JOINTS[j]} | " + " | ".join(cells) + " |")
        ref = [f"{results['robustness'][n][c]['reference_mean']:.1f}" for c in CLASSES]
        lines.append(f"| **reference** | {JOINTS[j]} | " + " | ".join(ref) + " |")
    lines += ["", "Gap to the reference (mean FIT − mean reference; worst seed in brackets):", ""]
    lines += ["| model | joint | " + " | ".join(CLASSES) + " |", "|---|---|" + "---:|" * 4]
    for j, n in enumerate(NETS):
        for label, key in blocks[: 2 if "robustness_paper" in results else 1]:
            e = results[key][n]
            cells = [
                f"{e[c]['mean_minus_reference']:+.1f} ({e[c]['worst_seed_minus_reference']:+.1f})"
                for c in CLASSES
            ]
            lines.append(f"| {label} | {JOINTS[j]} | " + " | ".join(cells) + " |")
    lines.append("")
    for label, key in blocks[: 2 if "robustness_paper" in results else 1]:
        t = results[f"targets_{key}"]
        lines.append(
            f"- {label}: mean within 1.5 points of the reference everywhere: "
            f"**{'yes' if t['mean_within_1.5_of_reference'] else 'no'}**; every seed within 3: "
            f"**{'yes' if t['every_seed_within_3_of_reference'] else 'no'}**; largest gap "
            f"{t['largest_gap']['mean_minus_reference']:+.1f} ({t['largest_gap']['net'].upper()}, "
            f"{t['largest_gap']['class']}); lowest mean FIT {t['lowest_mean_fit']['mean']:.1f} "
            f"({t['lowest_mean_fit']['net'].upper()}, {t['lowest_mean_fit']['class']})."
        )
    if "selection_check" in results:
        lines += [
            "",
            "Selection or training (the default; mean gap to the reference over seeds): the chosen"
            " model, each ensemble's best member on the validation record itself (a bound no "
            "choice of one member can pass, a committee can; its worst seed in brackets) and its "
            "median member:",
            "",
            "| joint | " + " | ".join(CLASSES) + " |",
            "|---|" + "---:|" * 4,
        ]
        for j, n in enumerate(NETS):
            sc, rb = results["selection_check"][n], results["robustness"][n]
            cells = [
                f"{rb[c]['mean_minus_reference']:+.1f} / {sc[c]['best_member']:+.1f} "
                f"({sc[c]['best_member_worst_seed']:+.1f}) / {sc[c]['median_member']:+.1f}"
                for c in CLASSES
            ]
            lines.append(f"| {JOINTS[j]} | " + " | ".join(cells) + " |")
    lines += ["", "Per seed (validation FIT %, joint 1 / joint 2):", ""]
    lines += ["| seed | model | " + " | ".join(CLASSES) + " |", "|---|---|" + "---:|" * 4]
    for i, seed in enumerate(seeds):
        for label, key in blocks[: 2 if "robustness_paper" in results else 1] + [
            ("reference", None)
        ]:
            cells = []
            for c in CLASSES:
                if key is None:
                    a, b = (results["robustness"][n][c]["reference"][i] for n in NETS)
                else:
                    a, b = (results[key][n][c]["fit"][i] for n in NETS)
                cells.append(f"{a:.1f} / {b:.1f}")
            lines.append(f"| {seed} | {label} | " + " | ".join(cells) + " |")
    fs = results["first_seed"]
    lines += [
        "",
        f"Coupling (seed {fs['seed']}): the reference FIT, and the same with the other joint's "
        "command held at home (what a joint's angle owes to the other joint's motion):",
        "",
        "| joint | " + " | ".join(CLASSES) + " |",
        "|---|" + "---:|" * 4,
    ]
    for j, n in enumerate(NETS):
        cells = [
            f"{fs['reference'][n][r]['fit']:.1f} → "
            f"{fs['reference_own_command_only'][n][r]['fit']:.1f}"
            for r in RECORD_OF.values()
        ]
        lines.append(f"| {JOINTS[j]} | " + " | ".join(cells) + " |")
    pt = results["paper_tables"]
    lines += [
        "",
        "The paper's Tables 1-2 as printed, free run (constant inputs in ±10 V, 81 levels):",
        "",
        "| network | steady-state period(s) [samples] | amplitude | mean output | "
        "slope of mean [per V] | corr(output, input) | validation FIT % |",
        "|---|---|---|---|---:|---:|---:|",
    ]
    for n in NETS:
        p = pt[n]
        fit = "n/a" if p["validation_fit"] is None else f"{p['validation_fit']:.0f}"
        k = p["non_periodic_levels"]
        extra = f" (+{k} non-periodic levels)" if k else ""
        lines.append(
            f"| Table {n[-1]} | {', '.join(map(str, p['constant_input_periods'])) or 'none'}"
            f"{extra}"
            f" | {p['amplitude_range'][0]:.2f}–{p['amplitude_range'][1]:.2f} | "
            f"{p['mean_range'][0]:.2f}–{p['mean_range'][1]:.2f} | "
            f"{p['mean_output_slope_per_volt']:.4f} | "
            f"{p['validation_corr_with_input']:.3f} | {fit} |"
        )
    t = results["timings"]
    env = results["environment"]
    lines += [
        "",
        f"Run: {t['total_s']:.0f} s wall on {env['cpu_count']} CPU(s) "
        f"(load average {env['load_start'][0]:.1f} at the start, {env['load_end'][0]:.1f} at the "
        f"end), jax {env['jax']}, {results['settings']['precision']}.",
        "",
    ]
    return "\n".join(lines)


def detail_markdown(results: dict) -> str:
    """Every record of the first seed: FIT%, NRMSE, RMSE per network."""
    lines = [
        "| model | joint | record | FIT % | NRMSE | RMSE [rad] |",
        "|---|---|---|---:|---:|---:|",
    ]
    for label, key in (("jaxdrn", "default"), ("paper config", "paper"), ("ARX", "arx")):
        if key not in results["first_seed"]:
            continue
        for j, n in enumerate(NETS):
            for rec, e in results["first_seed"][key][n].items():
                lines.append(
                    f"| {label} | {JOINTS[j]} | {rec} | {e['fit']:.2f} | {e['nrmse']:.4f} | "
                    f"{e['rmse']:.4f} |"
                )
    return "\n".join(lines) + "\n"


def table_markdown(model, title: str) -> str:
    """The learned parameters in the layout of the paper's Tables 1-2 (SISO networks)."""
    w1, w3 = np.asarray(model.w1), np.asarray(model.w3)
    b1, w2, b2 = np.asarray(model.b1), np.asarray(model.w2), float(model.b2)
    head = [f"ω¹{k + 1}ⱼ" for k in range(w1.shape[1])] + [f"ω³{k + 1}ⱼ" for k in range(w3.shape[1])]
    lines = [
        f"### {title}",
        "",
        "| j | " + " | ".join(head) + " | b¹ⱼ | ω²ⱼ |",
        "|---:|" + "---:|" * (len(head) + 2),
    ]
    for j in range(w1.shape[0]):
        vals = [*w1[j], *w3[j], b1[j], w2[j]]
        lines.append(f"| {j + 1} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    lines += [
        "",
        f"b⁽²⁾ = {b2:.4f}",
        "",
        f"(In normalised units: p/{INPUT_SCALING[1]:g} V in, c/{OUTPUT_SCALING[1]:g} rad out.)",
        "",
    ]
    return "\n".join(lines)


def plot_figure(path, t, u, y, c, title):
    """Fig. 4/5 layout: (a) input, (b) DRN response (plant dashed), (c) error, (d) the plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, u, "k", lw=1)
    ax[0].set_ylabel("p(t) [V]")
    ax[0].set_title(f"{title}\n(a) input signal")
    ax[1].plot(t, c, "C0", lw=1.2, label="DRN c(t)")
    ax[1].plot(t, y, "k--", lw=0.8, label="plant θ(t)")
    ax[1].set_ylabel("[rad]")
    ax[1].set_title("(b) response of the DRN")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(t, y - c, "C3", lw=1)
    ax[2].set_ylabel("e(t) [rad]")
    ax[2].set_title("(c) the error e(t) = θ(t) − c(t)")
    ax[3].plot(t, y, "k", lw=1)
    ax[3].set_ylabel("θ(t) [rad]")
    ax[3].set_title("(d) response of the model (the simulated robot)")
    ax[3].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _robot_settings(robot) -> dict:
    """The robot's physical parameters as plain numbers (for metrics.json)."""
    out = {}
    for part in ("arm", "motors"):
        obj = getattr(robot, part)
        for f in obj.__dataclass_fields__:
            v = getattr(obj, f)
            if hasattr(v, "shape"):
                out[f"{part}.{f}"] = np.asarray(v).tolist()
    out["B_d"] = np.asarray(robot.B_d).tolist()
    out["uncertainty"] = repr(robot.uncertainty)
    out["inductance"] = bool(robot.inductance)
    return out


# --------------------------------------------------------------------------------------------


def run_seed(args, robot, servo, configs, seed: int, log, first: bool) -> tuple[dict, dict]:
    """Records, training, baselines and scores of one seed; returns (scores, artefacts)."""
    t0 = time.perf_counter()
    recs = make_records(robot, servo, configs, seed, args.n_train, coupling=first)
    data_s = time.perf_counter() - t0
    scored = {
        "records": {k: {"t0": r["t0"], "n": r["n"], "class": r["class"]} for k, r in recs.items()}
    }
    scored["data_report"] = data_report(recs, robot)
    scored["timings"] = {"data_s": data_s}
    scored["reference"] = {r: score(recs[r]["y"], recs[r]["reference"]) for r in VALIDATION_RECORDS}
    if first:
        scored["reference_own_command"] = {
            r: score(recs[r]["y"], recs[r]["reference_own_command"]) for r in VALIDATION_RECORDS
        }
    artefacts = {"records": recs, "nets": {}}
    key = jax.random.key(seed)
    for i, (tag, cfg) in enumerate(configs):
        nets, info = train_config(args, cfg, recs, tag, jax.random.fold_in(key, 100 + i))
        evaluated = [f"train{_suffix(tag)}", f"stopping{_suffix(tag)}"]
        evaluated += [*selection_names(cfg, tag), *VALIDATION_RECORDS]
        scored[tag] = {
            r: score(recs[r]["y"], predict_config(cfg, nets, recs[r]["u"])) for r in evaluated
        }
        scored[f"ensemble_{tag}"] = info
        scored["timings"][f"{tag}_train_s"] = sum(v["train_s"] for v in info.values())
        arx, orders = fit_arx(recs, tag)
        scored[f"arx_{tag}"] = {r: score(recs[r]["y"], arx(recs[r]["u"])) for r in evaluated}
        scored[f"arx_orders_{tag}"] = orders
        artefacts["nets"][tag] = nets
        fits = " ".join(
            f"{c} {scored[tag][r]['fit'][0]:.1f}/{scored[tag][r]['fit'][1]:.1f}"
            for c, r in RECORD_OF.items()
        )
        log(
            f"      seed {seed}, {tag}: trained in {scored['timings'][f'{tag}_train_s']:.1f} s; "
            f"validation FIT% {fits}"
        )
    ref = scored["reference"]
    refs = " ".join(
        f"{c} {ref[r]['fit'][0]:.1f}/{ref[r]['fit'][1]:.1f}" for c, r in RECORD_OF.items()
    )
    log(f"      seed {seed}, reference: {refs}")
    return scored, artefacts


def main(argv=None) -> dict:
    """Run the whole reproduction; returns the metrics also written to DIR/metrics.json."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    log = lambda msg: print(msg, flush=True)
    robot, servo = jd.default_robot(), jd.PServo()
    configs = [("default", args.config)]
    configs += [] if args.no_paper_config else [("paper", args.paper_config)]
    for tag, cfg in configs:
        log(f"configuration {tag}: {cfg.describe()}")

    per_seed, first = [], None
    for i, seed in enumerate(args.seed_list):
        log(f"[seed {seed}] {i + 1}/{len(args.seed_list)}: records, training, baselines")
        scored, artefacts = run_seed(args, robot, servo, configs, seed, log, first=i == 0)
        per_seed.append(scored)
        if first is None:
            first = (scored, artefacts)

    results = {}
    scored, artefacts = first
    # the first seed's scores per network (train / stopping / every validation record)
    results["drn1"], results["drn2"] = (per_net(scored["default"])[n] for n in NETS)
    results["first_seed"] = {
        "seed": args.seed_list[0],
        "default": per_net(scored["default"]),
        "arx": per_net(scored["arx_default"]),
        "reference": per_net(scored["reference"]),
        "reference_own_command_only": per_net(scored["reference_own_command"]),
    }
    if "paper" in scored:
        results["first_seed"]["paper"] = per_net(scored["paper"])
    results["robustness"] = robustness(per_seed, "default")
    results["targets_robustness"] = targets(results["robustness"])
    results["robustness_arx"] = robustness(per_seed, "arx_default")
    if "paper" in scored:
        results["robustness_paper"] = robustness(per_seed, "paper")
        results["targets_robustness_paper"] = targets(results["robustness_paper"])
        results["robustness_arx_paper"] = robustness(per_seed, "arx_paper")
    results["ensembles"] = [{k: s[k] for k in s if k.startswith("ensemble_")} for s in per_seed]
    results["selection_check"] = selection_check(results["ensembles"])

    log("the paper's Tables 1-2 as printed: free run and the validation record")
    results["paper_tables"] = paper_tables(artefacts["records"]["validation"])
    for n in NETS:
        log(f"      Table {n[-1]}: {results['paper_tables'][n]}")

    tables = ["# Learned parameters (layout of the paper's Tables 1-2)", ""]
    for tag, nets in artefacts["nets"].items():
        for j, n in enumerate(NETS):
            # a committee is saved as its stack of members (load_model returns the stack,
            # jd.committee_predict runs it)
            size = jax.tree_util.tree_leaves(nets[n])[0].shape[0]
            model = nets[n] if size > 1 else best_member(nets[n])
            jd.save_model(out / f"{n}{'' if tag == 'default' else '_' + tag}.eqx", model)
            which = f", the first of its committee of {size}" if size > 1 else ""
            tables.append(
                table_markdown(
                    best_member(nets[n]), f"{n.upper()} ({JOINTS[j]}), {tag} configuration{which}"
                )
            )
    (out / "tables.md").write_text("\n".join(tables))
    if not args.no_plots:
        val, cfg = artefacts["records"]["validation"], args.config
        pred = predict_config(cfg, artefacts["nets"]["default"], val["u"])
        t = np.arange(val["u"].shape[0]) * DT + val["t0"]
        for j, (n, fig) in enumerate(zip(NETS, ("fig4_drn1.png", "fig5_drn2.png"), strict=True)):
            title = (
                f"{n.upper()}, {JOINTS[j]}: validation input (seed {args.seed_list[0]}), "
                "never used in training"
            )
            plot_figure(out / fig, t, val["u"][:, j], val["y"][:, j], pred[:, j], title)

    results["settings"] = {
        "robot": _robot_settings(robot),
        "servo": {
            "kind": "P (PServo: kd = 0)",
            "kp": np.asarray(servo.kp).tolist(),
            "kd": np.asarray(servo.kd).tolist(),
        },
        "dt": DT,
        "settle_samples": SETTLE,
        "n_train": args.n_train,
        "seeds": args.seed_list,
        "records": {k: {"t0": v["t0"], "n": v["n"]} for k, v in scored["records"].items()},
        "record_classes": {k: v["class"] for k, v in scored["records"].items()},
        "records_by_seed": [
            {k: {"t0": v["t0"], "n": v["n"]} for k, v in s["records"].items()} for s in per_seed
        ],
        "configs": {tag: cfg.describe() for tag, cfg in configs},
        "arx": {tag: per_seed[0][f"arx_orders_{tag}"] for tag, _ in configs},
        "members": args.config.members,
        "members_paper": args.paper_config.members,
        "epochs": args.epochs,
        "method": args.method,
        "gradient": args.gradient,
        "learning_rate": args.learning_rate if args.method != "lm" else None,
        "precision": "float32" if args.float32 else "float64",
        "input_scaling": INPUT_SCALING,
        "output_scaling": OUTPUT_SCALING,
        "signal_amplitude": AMPLITUDE,
        "quick": args.quick,
        "data_report": [s["data_report"] for s in per_seed],
    }
    results["environment"] = {
        "jax": jax.__version__,
        "jaxdrn": jd.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_start": list(load_start),
        "load_end": list(os.getloadavg()),
    }
    results["timings"] = {
        "per_seed": [s["timings"] for s in per_seed],
        "total_s": time.perf_counter() - t_start,
    }
    md = results_markdown(results) + "\nFirst seed, every record:\n\n" + detail_markdown(results)
    (out / "metrics.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(md)
    if args.docs:
        docs = Path(args.docs)
        docs.mkdir(parents=True, exist_ok=True)
        (docs / "reproduce-results.md").write_text(
            "# Reproduction results\n\nWritten by `python examples/reproduce_paper.py "
            + " ".join(argv if argv is not None else sys.argv[1:])
            + "` (do not edit by hand).\n\n"
            + md
        )
        for fig in ("fig4_drn1.png", "fig5_drn2.png"):
            if (out / fig).exists():
                shutil.copy(out / fig, docs / fig)
    log(md)
    log(
        f"wrote {out}/metrics.json, results.md, tables.md, figures and models in "
        f"{results['timings']['total_s']:.1f} s"
    )
    return results


if __name__ == "__main__":
    main()
