"""`identify`: from measured records to a chosen, self-contained DRN, with the candidate table.

The procedure is meant for data nobody tuned it on:

1. Every training record is split in time: the first part trains, the last `holdout` part is
   held out (never trained on). Test data passed as `validation` is used only for the reported
   metrics, never for a decision.
2. Normalisation (mean and standard deviation of every input and output channel of the training
   part) is stored in the network, so a saved model is self-contained.
3. Each candidate (hidden size x delay orders) is an ensemble of K initialisations trained at
   once with Levenberg-Marquardt (`fit_records`): a series-parallel warm start, then closed loop
   (simulation error) for `search_epochs`, every record rolled out from its own initial window,
   each phase stopped early on the hold-out part; optionally with weight decay or Bayesian
   regularisation. Long records are cut for this search (a window of `search_samples` per
   record) to bound its cost. A share `linear_init` of every ensemble starts from the best ARX
   model the candidate's delays can hold (`linear_start`, `drn_from_arx`), free-running as that
   ARX does, and skips the warm start; the rest starts from random weights.
4. Where ensembles hold both, the linear-initialised members are kept unless the random
   members' median score over all candidates is lower by more than 2 standard errors of the
   difference (`_initialisation_family`), and the choice below is among the kept members.
   The candidate with the smallest score of any member wins: the hold-out free-run NRMSE (each
   hold-out record started from its own initial window), or the member's free-run NRMSE on the
   records it trained on where that is larger (`criterion="guarded"`, the default; the same rule
   keeps each member's best iterate and stops its training). A network that does better on a
   short hold-out part than on its own training data is under-trained and its hold-out score
   is luck; ranking by the hold-out part alone picked such networks. Only the better half of the
   winner's ensemble trains on, to `epochs`, and its best member is refined on the whole
   training part (when the search used a window of it).
5. Every member is scored, and the delivered network simulates, with its outputs saturated at
   the training range widened by `output_margin` of it each side (`output_bounds`), and a
   member whose unsaturated free run leaves a wider band (`STRESS_MARGIN`) on the stress run
   (`_stress_records`:
   the training inputs twice in a row, and holds of the inputs at their extremes from the
   extreme outputs) is not chosen: a network stable along the training records can still
   hold an unstable equilibrium inside their range, which a new record may visit.
6. Optionally (`committee` > 1, records searched whole): committees of the chosen candidate's
   best 2, 3, ... members (`committee_network`: the mean of their one-step maps, run in closed
   loop) are scored like a member, and the best of them and the best single member is
   delivered.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._data import IOData, as_records
from ._drn import DRN
from ._ensemble import init_ensemble
from ._fit_records import CRITERIA, TRAINING, fit_records
from ._predict import predict, prediction_metrics, window_length
from ._validate import check_positive_int

REPORTED = ("rmse", "nrmse", "fit")


def normalisation(data) -> tuple[tuple, tuple]:
    """Per-channel (offset, scale) of inputs and outputs: the pooled mean and standard deviation.

    A constant channel gets scale 1 (it carries no information to normalise).

    **Arguments:**

    - `data`: an `IOData` or a list of them (the training data only).

    **Returns:** `(input_scaling, output_scaling)` in the form `DRN(input_scaling=...)` takes.
    """
    records = as_records(data)

    def stats(arrays):
        a = np.concatenate(arrays)
        mean, std = a.mean(axis=0), a.std(axis=0)
        std = np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)
        return tuple(mean.tolist()), tuple(std.tolist())

    return stats([r.u for r in records]), stats([r.y for r in records])


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One model structure of the search: hidden neurons and delay orders.

    **Attributes:**

    - `hidden`: tanh neurons.
    - `input_order`: number of input taps, delays 0..input_order-1.
    - `output_order`: number of fed-back outputs, delays 1..output_order.
    """

    hidden: int
    input_order: int
    output_order: int

    @property
    def input_delays(self) -> tuple[int, ...]:
        """Input delays 0..input_order-1."""
        return tuple(range(self.input_order))

    @property
    def feedback_delays(self) -> tuple[int, ...]:
        """Feedback delays 1..output_order."""
        return tuple(range(1, self.output_order + 1))


def candidate_grid(hidden=(4, 10), orders=((2, 2), (3, 3))) -> list[Candidate]:
    """All combinations of hidden sizes and (input order, output order) pairs.

    **Arguments:**

    - `hidden`: hidden sizes.
    - `orders`: pairs (number of input taps, number of fed-back outputs).

    **Returns:** a list of `Candidate`.
    """
    out = []
    for o in orders:
        if not (isinstance(o, (tuple, list)) and len(o) == 2):
            raise ValueError(f"`orders` must hold pairs (input order, output order); got {o!r}.")
        for h in hidden:
            out.append(
                Candidate(
                    check_positive_int("hidden", h),
                    check_positive_int("input order", o[0]),
                    check_positive_int("output order", o[1]),
                )
            )
    if not out:
        raise ValueError("the candidate grid is empty; give at least one hidden size and order.")
    return out


@dataclasses.dataclass
class Identification:
    """Outcome of `identify`.

    **Attributes:**

    - `model`: the chosen DRN (normalisation included).
    - `candidates`: the candidate table, a list of dicts (structure, parameters, hold-out scores
      of the best and the median member, the best member's effective number of parameters
      gamma with Bayesian regularisation and its decay lam, diverged members, the members the
      stress run excluded, seconds).
    - `chosen`: index of the winning candidate in `candidates`.
    - `metrics`: {"train", "holdout", and "validation" when given} -> {"free_run", "one_step"} ->
      {"rmse", "nrmse", "fit"} lists per output; and "linear_baseline": the best ARX model's
      orders and free-run scores on the validation records (else the hold-out ones),
      `linear_baseline`.
    - `settings`: everything that decided the result (JSON-able).
    - `seconds`: wall time of the whole run.
    - `stages`: {"search", "continued", "refined", "scoring"} -> {"wall", "cpu"} seconds of
      each stage (process CPU time too, since wall time says little on a shared machine).
    """

    model: DRN
    candidates: list
    chosen: int
    metrics: dict
    settings: dict
    seconds: float
    stages: dict = dataclasses.field(default_factory=dict)

    def table(self) -> str:
        """The candidate table as Markdown."""
        head = (
            "| # | hidden | input delays | feedback delays | params | score (best) | "
            "hold-out NRMSE | training NRMSE | score (median) | gamma | diverged | s |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
        )
        rows = []
        for i, c in enumerate(self.candidates):
            mark = " **chosen**" if i == self.chosen else ""
            rows.append(
                f"| {i}{mark} | {c['hidden']} | {c['input_delays']} | {c['feedback_delays']} | "
                f"{c['n_params']} | {c['score']:.4g} | {c['holdout_nrmse']:.4g} | "
                f"{c['train_nrmse']:.4g} | {c['score_median']:.4g} | "
                f"{'-' if c['gamma'] is None else format(c['gamma'], '.1f')} | "
                f"{c['diverged']} | {c['seconds']:.1f} |"
            )
        return head + "\n".join(rows)


class _Stages:
    """Wall and process CPU seconds between marks."""

    def __init__(self):
        self.times, self.last = {}, (time.perf_counter(), time.process_time())

    def mark(self, name: str) -> dict:
        now = (time.perf_counter(), time.process_time())
        self.times[name] = {"wall": now[0] - self.last[0], "cpu": now[1] - self.last[1]}
        self.last = now
        return self.times


def _say(progress, text):
    if progress:
        print(text, file=sys.stderr, flush=True)


def _score(model, records) -> float:
    """Mean over outputs of the free-run NRMSE (inf when the run is not finite)."""
    try:
        nrmse = prediction_metrics(model, records, math.inf)["nrmse"]
    except ValueError:  # a diverged member: non-finite outputs
        return math.inf
    value = float(np.mean(nrmse))
    return value if math.isfinite(value) else math.inf


def _guarded_score(model, trained, hold) -> float:
    """The hold-out score, or the score on the records the model trained on where larger."""
    return max(_score(model, hold), _score(model, trained))


def _search_window(records: list[IOData], n: int) -> list[IOData]:
    """At most `n` samples per record (the last ones, nearest the hold-out part)."""
    return [r if r.n_samples <= n else r.segment(r.n_samples - n) for r in records]


OUTPUT_MARGIN = 0.5
"""Share of the training output range by which `identify`'s output bounds extend it each side."""


def output_bounds(data, margin: float = OUTPUT_MARGIN) -> tuple[tuple, tuple]:
    """Bounds around the outputs of records: their range, widened by `margin` of it each side.

    A measured output that the training records never took is evidence the model does not
    have; half the range beyond either end (the default) leaves room to extrapolate while
    keeping a free run from wandering off to levels the system never reached.

    **Arguments:**

    - `data`: an `IOData` or a list of them (the training records).
    - `margin`: the widening, a share of the range, >= 0.

    **Returns:** `(lower, upper)` per output channel, as `DRN.with_output_bounds` takes. A
    constant channel gets a width of 1 (in its units) to widen by.
    """
    if isinstance(margin, bool) or not isinstance(margin, (int, float, np.floating)):
        raise TypeError(f"`output_margin` must be a number >= 0 or None; got {margin!r}.")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"`output_margin` must be a finite number >= 0 or None; got {margin!r}.")
    y = np.concatenate([r.y for r in as_records(data)])
    low, high = y.min(axis=0), y.max(axis=0)
    width = np.where(high > low, high - low, 1.0)
    return tuple((low - margin * width).tolist()), tuple((high + margin * width).tolist())


STRESS_MARGIN = 1.5
"""The stress run's band: the training output range widened by this share of it each side.

Wider than the saturation bounds: the stress run looks for runaways, not for steady states a
little beyond the data. A linear-initialised member of the tanks-like stand-in held at its
largest input settles 1.1 ranges above the training range (the multisine never dwelt there, and
the tanks saturate); the seven runaways of the buck converter's seed-0 search left it by 2.3 to
141 ranges. Chosen between those two design observations."""


def _bounded(models: DRN, bounds) -> DRN:
    return models if bounds is None else models.with_output_bounds(bounds)


HOLD_LEVELS = (0.0, 0.5, 1.0)
"""Quantiles of the training inputs and outputs the hold stress runs combine (`_stress_records`)."""


def _stress_records(records: list[IOData]) -> list[IOData]:
    """The free runs a member must keep within its output bounds to be chosen.

    - Each training record's inputs played twice in a row, from its own initial window: a run
      twice as long as any the training saw, restarted by the jump at the seam.
    - Holds: every input channel held at one quantile of its training values (0, 1/2, 1), from
      an initial window with every output at one quantile of its own (0, 1/2, 1), for as long
      as the longest record. A network can be stable along the training trajectories and still
      have an unstable equilibrium inside the region they span: a new record of the same kind
      that lingers there then sends the free run away (a measured buck converter: a member
      with 57 % FIT on its hold-out part drifted from 15 V to 149 V at a constant input seen in
      training). Holding the inputs at their extremes from the extreme outputs visits those
      corners of the operating region.
    """
    doubled = [r._like(np.concatenate([r.u, r.u]), np.concatenate([r.y, r.y]), name=f"{r.name} x2")
               for r in records]  # fmt: skip
    u = np.concatenate([r.u for r in records])
    y = np.concatenate([r.y for r in records])
    n = max(r.n_samples for r in records)
    holds = []
    for qu in HOLD_LEVELS:
        for qy in HOLD_LEVELS:
            level_u, level_y = np.quantile(u, qu, axis=0), np.quantile(y, qy, axis=0)
            holds.append(records[0]._like(np.tile(level_u, (n, 1)), np.tile(level_y, (n, 1)),
                                          name=f"hold u q{qu} y q{qy}"))  # fmt: skip
    return doubled + holds


def _leaves_bounds(model: DRN, stress, band=None) -> bool:
    """Whether the unsaturated free run of `model` over the stress records leaves `band`
    (`(lower, upper)`; default the model's own output bounds)."""
    free = model.with_output_bounds(None)
    low, high = (np.asarray(b) for b in (model.output_bounds if band is None else band))
    try:
        sims = [p.y.reshape(p.n_samples, -1) for p in predict(free, stress, math.inf)]
    except ValueError:  # non-finite outputs
        return True
    return any(np.any(~np.isfinite(y) | (y < low) | (y > high)) for y in sims)


def _member(models, i: int) -> DRN:
    """Member `i` of a stacked ensemble."""
    return jax.tree_util.tree_map(lambda a: a[i], models)


def _member_scores(models, k: int, hold, trained=None) -> list[float]:
    """Each member's selection score: hold-out NRMSE, guarded by `trained` records when given."""
    if trained is None:
        return [_score(_member(models, i), hold) for i in range(k)]
    return [_guarded_score(_member(models, i), trained, hold) for i in range(k)]


def _stress_flags(models, k: int, stress) -> np.ndarray:
    """(k,) bools: the members whose free run over the stress records leaves the stress band
    (`stress` = (records, band), or None)."""
    if stress is None:
        return np.zeros(k, bool)
    # A loop, not a vmap over members: every candidate is a new structure, so what it pays is
    # the first call, and the loop's holds reuse the free run the member scores compiled for
    # the (equally long) search window. Vmapped over members and records (measured on a
    # loaded 2-core machine, 12 members, hidden 4 to 11) the first call took 5.0-8.6 s
    # against the loop's 2.4-4.8 s; only repeated calls were faster (0.09 s against 0.8 s).
    return np.array([_leaves_bounds(_member(models, i), *stress) for i in range(k)])


def _excluded(scores, flags) -> list[float]:
    """Scores with the flagged members' set to inf (they are not chosen)."""
    return [math.inf if f else s for s, f in zip(scores, flags, strict=True)]


def committee_network(members) -> DRN:
    """One DRN whose output is the mean of several networks' outputs, fed back as the mean.

    The networks must share their structure (delays, channels, normalisation, hidden size),
    e.g. the members of one candidate. Their hidden layers are placed side by side and every
    output weight is divided by their number, so at every step eqs. (9)-(11) give c(t) =
    (1/M) sum_m [W2_m tanh(W1_m z_in(t) + W3_m z_fb(t) + b1_m) + b2_m], where z_fb holds the
    committee's own past outputs: the average of the members' one-step maps, run in closed loop
    (not the average of their separate free runs). Averaging networks that fit the data about
    equally well cancels part of what each learned from its own initialisation and noise
    (ensemble averaging); the committee has M times the hidden neurons.

    **Arguments:**

    - `members`: a non-empty list of single DRNs of one configuration (`stack_drns`' rule), or
      a stacked DRN (every member of its leading axis).

    **Returns:** a `DRN` with `M * hidden` neurons and the members' output bounds.
    """
    from ._drn import stack_drns

    stacked = members if isinstance(members, DRN) else stack_drns(list(members), name="members")
    if stacked.w1.ndim != 3:
        raise TypeError("`members` must be a list of single DRNs or a stacked DRN.")
    m, first = int(stacked.w1.shape[0]), _member(stacked, 0)
    net = DRN(
        m * first.hidden, key=jax.random.PRNGKey(0), n_in=first.n_in, n_out=first.n_out,
        input_delays=first.input_delays, feedback_delays=first.feedback_delays,
        input_scaling=first.input_scaling, output_scaling=first.output_scaling,
        output_bounds=first.output_bounds, dtype=first.w1.dtype,
    )  # fmt: skip
    side = lambda a: a.reshape((-1,) + a.shape[2:])  # (M, h, ...) -> (M * h, ...)
    w2 = jnp.moveaxis(stacked.w2, 0, -2).reshape(stacked.w2.shape[1:-1] + (-1,)) / m
    return eqx.tree_at(
        lambda n: (n.w1, n.w3, n.b1, n.w2, n.b2),
        net,
        (side(stacked.w1), side(stacked.w3), side(stacked.b1), w2, stacked.b2.mean(axis=0)),
    )


def _committee_choice(models, scores, score, stress=None) -> tuple:
    """The delivered network among the best member and committees of the best 2, 3, ... members
    (`committee_network`), by the selection score `score(network)`; a committee whose
    unsaturated free run leaves the stress band (`stress` = (records, band)) is not chosen.

    **Returns:** `(network, size, scores)`: the winner, its number of members (1: the single
    best member) and the score of every size tried (1 first)."""
    order = [int(i) for i in np.argsort(scores) if math.isfinite(scores[i])]
    nets, tried = [_member(models, order[0])], [float(scores[order[0]])]
    for size in range(2, len(order) + 1):
        net = committee_network([_member(models, i) for i in order[:size]])
        value = score(net)
        if stress is not None and _leaves_bounds(net, *stress):
            value = math.inf
        nets.append(net)
        tried.append(value)
    size = 1 + int(np.argmin(tried))
    return nets[size - 1], size, tried


def _row(cand: Candidate, res, scores, seconds: float, hold, trained) -> dict:
    """One row of the candidate table from its `fit_records` outcome and member scores."""
    j = int(np.argmin(scores))
    best = _member(res.models, j)
    return {
        "hidden": cand.hidden,
        "input_delays": list(cand.input_delays),
        "feedback_delays": list(cand.feedback_delays),
        "n_params": _member(res.models, 0).n_params,
        "score": scores[j],
        "holdout_nrmse": _score(best, hold),
        "train_nrmse": _score(best, trained),
        "score_median": float(np.median(scores)),
        "diverged": int(np.sum(~np.isfinite(scores))),
        "epochs": int(np.max(res.best_epoch)),
        "gamma": None if res.gamma is None else float(res.gamma[j]),
        "decay": float(res.decay[j]),
        "seconds": seconds,
    }


def _all_metrics(model, parts: dict) -> dict:
    out = {}
    for name, records in parts.items():
        out[name] = {}
        for label, k in (("free_run", math.inf), ("one_step", 1)):
            m = prediction_metrics(model, records, k)
            out[name][label] = {key: np.asarray(m[key]).tolist() for key in REPORTED}
    return out


def _arx_free_run(arx, record: IOData) -> tuple[np.ndarray, np.ndarray]:
    """An ARX model's free run of a record from its own initial window: (measured, simulated)."""
    hy, hu = arx.na, arx.nk + arx.nb - 1
    h = max(hy, hu, 1)
    if record.n_samples <= h:
        raise ValueError(f"record {record.name!r} is too short for ARX orders {arx.na, arx.nb}.")
    from ._arx import _simulate_host  # NumPy: no compilation per candidate order

    y_init = record.y[h - hy : h][::-1] if hy else None
    u_init = record.u[h - hu : h][::-1] if hu else None
    sim = _simulate_host(arx, np.asarray(record.u[h:], np.float64), y_init, u_init)
    return record.y[h:], sim.reshape(record.y[h:].shape)


ARX_ORDERS = tuple(itertools.product((1, 2, 3, 4), (1, 2, 3, 4), (0, 1)))
"""The (na, nb, nk) the linear baseline chooses among (`choose_arx`'s default grid)."""


def _best_arx(fit_parts, hold_parts, orders, cache: dict):
    """The ARX with a constant, among `orders`, with the lowest hold-out score
    (`_arx_holdout_score`), each fitted once by least squares on `fit_parts` (`cache`:
    {(na, nb, nk): (model or None, score)}). Returns `(arx, score)`; `(None, inf)` if none runs
    finite."""
    from ._arx import fit_arx_or_none

    best, best_score = None, math.inf
    for na, nb, nk in orders:
        if (na, nb, nk) not in cache:
            arx = fit_arx_or_none([r.u for r in fit_parts], [r.y for r in fit_parts],
                                  na=na, nb=nb, nk=nk, intercept=True)  # fmt: skip
            score = math.inf if arx is None else _arx_holdout_score(arx, hold_parts)
            cache[(na, nb, nk)] = (arx, score)
        arx, score = cache[(na, nb, nk)]
        if score < best_score:
            best, best_score = arx, score
    return best, best_score


def linear_baseline(fit_parts, hold_parts, scored, cache: dict | None = None) -> dict | None:
    """The best ARX model with a constant term scored in free run on `scored`.

    Its orders are chosen among `ARX_ORDERS` by the same hold-out score as the linear starts
    (`linear_start`): the mean over outputs of the free-run NRMSE on all hold-out records, each
    run from its own measured initial window (measured levels rarely start at zero, and a
    linear model judged from a zero start is judged on its transient).

    **Arguments:**

    - `fit_parts`, `hold_parts`: the training and hold-out records.
    - `scored`: the records to score (the validation records, else the hold-out ones).
    - `cache`: optional dict shared with `linear_start` ({(na, nb, nk): (model, score)}).

    **Returns:** {"orders": [na, nb, nk], "free_run": {"rmse", "nrmse", "fit"} lists}, or None
    when no ARX of those orders runs finite.
    """
    from ._metrics import metrics

    arx, _ = _best_arx(fit_parts, hold_parts, ARX_ORDERS, {} if cache is None else cache)
    if arx is None:
        return None
    pairs = [_arx_free_run(arx, r) for r in scored]
    m = metrics(np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs]))
    return {
        "orders": [int(arx.na), int(arx.nb), int(arx.nk)],
        "free_run": {key: np.asarray(m[key]).tolist() for key in REPORTED},
    }


def _arx_holdout_score(arx, hold_parts) -> float:
    """An ARX model's mean free-run NRMSE over outputs on the hold-out records (inf if not
    finite, or if a record is too short for its orders), each record run from its own initial
    window."""
    from ._metrics import metrics

    if any(r.n_samples <= max(arx.na, arx.nk + arx.nb - 1, 1) for r in hold_parts):
        return math.inf
    with np.errstate(all="ignore"):
        pairs = [_arx_free_run(arx, r) for r in hold_parts]
    meas = np.concatenate([p[0] for p in pairs])
    sim = np.concatenate([p[1] for p in pairs])
    if not np.all(np.isfinite(sim)):
        return math.inf
    value = float(np.mean(metrics(meas, sim)["nrmse"]))
    return value if math.isfinite(value) else math.inf


def linear_start(fit_parts, hold_parts, cand: Candidate, cache: dict | None = None):
    """The best ARX model (with a constant) that a candidate's delays can hold, for its linear
    initialisation (`drn_from_arx`).

    Every ARX with na <= the candidate's output order and nk + nb <= its input order is fitted
    by least squares on `fit_parts` and scored in free run on `hold_parts` (each record from
    its own initial window; the score `linear_baseline` chooses by); the best wins. Never sees
    test data.

    **Arguments:**

    - `fit_parts`, `hold_parts`: the training and hold-out records.
    - `cand`: the candidate.
    - `cache`: optional dict reused across candidates ({(na, nb, nk): (model, score)}).

    **Returns:** `(arx, hold-out NRMSE)`, or `(None, inf)` when no ARX runs finite.
    """
    orders = [
        (na, nb, nk)
        for na in range(1, cand.output_order + 1)
        for nk in range(cand.input_order)
        for nb in range(1, cand.input_order - nk + 1)
    ]
    return _best_arx(fit_parts, hold_parts, orders, {} if cache is None else cache)


def _linear_members(models: DRN, arx, n: int) -> DRN:
    """The ensemble with its first `n` members replaced by their linear initialisation."""
    from ._arx import drn_from_arx

    members = [
        drn_from_arx(arx, _member(models, i)) if i < n else _member(models, i)
        for i in range(_size(models))
    ]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members)


def _size(models: DRN) -> int:
    return int(models.w1.shape[0])


FAMILY_MARGIN = 2.0
"""Standard errors by which the random family's median score must beat the linear one's."""


def _median_se(scores: np.ndarray) -> float:
    """Standard error of the median of `scores` (finite ones): 1.2533 sigma / sqrt(n), sigma
    from the median absolute deviation (robust to the few far-off members an ensemble has)."""
    finite = scores[np.isfinite(scores)]
    if finite.size == 0:
        return math.inf
    sigma = 1.4826 * float(np.median(np.abs(finite - np.median(finite))))
    return 1.2533 * sigma / math.sqrt(finite.size)


def _initialisation_family(trained, margin: float = FAMILY_MARGIN) -> dict | None:
    """Which initialisation the choice keeps, where candidates have linear and random members.

    Which start suits the data is a setting like the structure, so it is decided from all the
    members' scores pooled over the candidates, by their medians (far steadier than the one
    luckiest member). The two families are not on an equal footing: a linear-initialised
    member starts at the best linear model and its best iterate is kept along a path from it,
    so it departs from the linear model only as far as the data asked; a random start explores.
    As in the one-standard-error rule of model selection, the simpler, anchored family is kept
    unless the random family's median is lower by more than `margin` standard errors of the
    difference of the two medians (`_median_se`): a hold-out part of a few hundred samples
    tells the families apart only that well, and where it cannot, extrapolation beyond it is
    what matters and favours the anchored start. (With the plain lower median, random members
    won the real Cascaded Tanks hold-out part by 0.04-0.05 NRMSE, about 1.5 standard errors,
    and extrapolated to the test record far worse than the linear ones.)

    **Returns:** {"chosen": "linear" | "random", "linear_median", "random_median",
    "difference_se", "margin"}, or None where no candidate holds both kinds.
    """
    mixed = [(sc, lin) for _, sc, lin in trained if lin.any()]
    if not mixed or all(lin.all() for _, lin in mixed):
        return None
    pool = lambda want: np.asarray(
        [s for _, sc, lin in trained for s, f in zip(sc, lin, strict=True) if f == want], float
    )
    lin_scores, rand_scores = pool(True), pool(False)
    lin_med, rand_med = float(np.median(lin_scores)), float(np.median(rand_scores))
    se = math.hypot(_median_se(lin_scores), _median_se(rand_scores))
    if not math.isfinite(lin_med):
        pick = "random" if math.isfinite(rand_med) else "linear"
    elif not math.isfinite(rand_med):
        pick = "linear"
    else:
        pick = "random" if rand_med < lin_med - margin * se else "linear"
    return {
        "chosen": pick,
        "linear_median": lin_med,
        "random_median": rand_med,
        "difference_se": se,
        "margin": margin,
    }


def _restricted(scores, linear, family) -> list[float]:
    """Member scores with the members of the losing initialisation family set to inf."""
    if family is None:
        return list(scores)
    keep = linear if family["chosen"] == "linear" else ~linear
    return [s if f else math.inf for s, f in zip(scores, keep, strict=True)]


def identify(
    train,
    *,
    validation=None,
    holdout: float = 0.2,
    hidden=(4, 10),
    orders=((2, 2), (3, 3)),
    ensemble: int = 12,
    epochs: int = 100,
    search_epochs: int = 30,
    max_fail: int = 8,
    refine_epochs: int = 20,
    search_samples: int = 5_000,
    training: str = "open-closed",
    warm_start_epochs: int = 30,
    regularisation=None,
    criterion: str = "guarded",
    linear_init: float = 0.5,
    output_margin: float | None = OUTPUT_MARGIN,
    committee: int = 1,
    seed: int = 0,
    dtype=None,
    progress: bool = False,
) -> Identification:
    """Identify a DRN from measured records with automatic set-up and model selection.

    **Arguments:**

    - `train`: the training records, an `IOData` or a list of them (several experiments).
    - `validation`: optional test records, used only for the reported metrics.
    - `holdout`: the share at the end of every training record held out for early stopping
      and for choosing the candidate and member (never trained on).
    - `hidden`: hidden sizes to search.
    - `orders`: (input taps, fed-back outputs) pairs to search: (2, 2) is the paper's
      input delays (0, 1) and feedback delays (1, 2).
    - `ensemble`: initialisations per candidate, trained at once.
    - `epochs`: most closed-loop Levenberg-Marquardt epochs of the chosen candidate.
    - `search_epochs`: most closed-loop epochs of every candidate before the choice; only the
      better half of the chosen candidate's ensemble then trains on, to `epochs`.
    - `max_fail`: epochs without a better hold-out error before a member stops.
    - `refine_epochs`: epochs of the winner on the whole training part when the search used a
      window of it (0: no refinement).
    - `search_samples`: at most this many samples per record train the candidates (long records
      are cut to their last `search_samples` samples before the hold-out part).
    - `training`: `"open-closed"` (series-parallel warm start for `warm_start_epochs`, then
      closed loop) or `"closed"` (closed loop only).
    - `warm_start_epochs`: most open-loop epochs of the warm start.
    - `regularisation`: None (early stopping on the hold-out part only), a weight decay lam >= 0,
      or `"bayes"` (Bayesian regularisation as MATLAB's trainbr; gamma is reported).
    - `criterion`: what ranks members and candidates, keeps each member's best iterate and
      stops its training: `"guarded"` (the hold-out free-run error, or the error on the records
      the member trained on where that is larger) or `"holdout"` (the hold-out error alone).
    - `linear_init`: the share of every candidate's members that start from the best ARX model
      its delays can hold (`linear_start`, `drn_from_arx`: the network's free run starts at the
      ARX's, and the best iterate is kept from there), skipping the warm start; the others
      start from random weights. 0: all random. Where both kinds are present, which kind the
      choice keeps is decided as in step 4 of the module notes (`settings["initialisation"]`).
    - `output_margin`: the delivered network, and every member while it is scored, saturates
      its simulated output at the training records' output range widened by this share of it
      each side (`output_bounds`, `DRN.with_output_bounds`; saved with the model), and a member
      whose unsaturated free run leaves the range widened by `STRESS_MARGIN` (1.5) of it on the
      stress run (the training inputs twice in a row; holds of the inputs at their quantiles)
      is not chosen (unless every member does). None: neither.
    - `committee`: most members averaged into the delivered network (`committee_network`):
      where the search trained on the whole training part, committees of the chosen
      candidate's best 2, 3, ... (up to this many) members are scored like a member, and the
      best of them and the best single member is delivered. 1 (the default): the best member.
    - `seed`: seed of the initialisations.
    - `dtype`: floating dtype of the networks (default JAX's default float).
    - `progress`: print progress lines to stderr.

    **Returns:** an `Identification`.
    """
    t_start = time.perf_counter()
    clock = _Stages()
    records = as_records(train, "train")
    tests = as_records(validation, "validation") if validation is not None else None
    if tests is not None and (tests[0].n_in, tests[0].n_out) != (records[0].n_in, records[0].n_out):
        raise ValueError("`validation` must have the same input and output channels as `train`.")
    grid = candidate_grid(hidden, orders)
    if isinstance(holdout, bool) or not isinstance(holdout, (int, float, np.floating)):
        raise TypeError(f"`holdout` must be a number in (0, 1); got {holdout!r}.")
    if not 0.0 < float(holdout) < 1.0:
        raise ValueError(f"`holdout` must be in (0, 1); got {holdout!r}.")
    k = check_positive_int("ensemble", ensemble)
    check_positive_int("epochs", epochs)
    check_positive_int("search_epochs", search_epochs)
    check_positive_int("max_fail", max_fail)
    check_positive_int("refine_epochs", refine_epochs, minimum=0)
    check_positive_int("search_samples", search_samples, minimum=10)
    check_positive_int("warm_start_epochs", warm_start_epochs, minimum=0)
    check_positive_int("committee", committee)
    if training not in TRAINING:
        raise ValueError(f"`training` must be one of {TRAINING}; got {training!r}.")
    if criterion not in CRITERIA:
        raise ValueError(f"`criterion` must be one of {CRITERIA}; got {criterion!r}.")
    if isinstance(linear_init, bool) or not isinstance(linear_init, (int, float, np.floating)):
        raise TypeError(f"`linear_init` must be a number in [0, 1]; got {linear_init!r}.")
    if not 0.0 <= float(linear_init) <= 1.0:
        raise ValueError(f"`linear_init` must be in [0, 1]; got {linear_init!r}.")
    # saturation of every member's simulated output around the training range (computed here,
    # so a bad `output_margin` fails before any training)
    bounds = None if output_margin is None else output_bounds(records, output_margin)
    guarded = criterion == "guarded"
    train_kw = dict(regularisation=regularisation, max_fail=max_fail, criterion=criterion)
    h_max = max(max(c.input_order - 1, c.output_order) for c in grid)
    fit_parts, hold_parts = [], []
    for r in records:
        if r.n_samples < 4 * (h_max + 1) / min(holdout, 1 - holdout):
            raise ValueError(
                f"training record {r.name!r} has {r.n_samples} samples: too few for delays up to "
                f"{h_max} and a {holdout:.0%} hold-out part."
            )
        a, b = r.split(1.0 - holdout)
        fit_parts.append(a)
        hold_parts.append(b)
    in_scale, out_scale = normalisation(fit_parts)
    search = _search_window(fit_parts, search_samples)
    n_fit = sum(r.n_samples for r in fit_parts)
    n_search = sum(r.n_samples for r in search)
    _say(
        progress,
        f"identify: {len(records)} record(s), {n_fit} training + "
        f"{sum(r.n_samples for r in hold_parts)} hold-out samples; {len(grid)} candidates x "
        f"{k} members" + (f" on a {n_search}-sample window" if n_search < n_fit else ""),
    )
    key = jax.random.PRNGKey(seed)
    first = min(search_epochs, epochs)
    n_linear = int(round(linear_init * k))
    arx_cache: dict = {}
    table, trained, unexcluded = [], [], []
    # the stress run excludes members whose unsaturated free run leaves a wider band around
    # the training range (step 4 of the notes)
    band = None if bounds is None else output_bounds(records, max(output_margin, STRESS_MARGIN))
    stress = None if bounds is None else (_stress_records(search), band)
    for i, cand in enumerate(grid):
        t0 = time.perf_counter()
        keys = jax.random.split(jax.random.fold_in(key, i), k)
        models = init_ensemble(
            keys, cand.hidden, n_in=records[0].n_in, n_out=records[0].n_out,
            input_delays=cand.input_delays, feedback_delays=cand.feedback_delays,
            input_scaling=in_scale, output_scaling=out_scale, dtype=dtype,
        )  # fmt: skip
        linear = np.zeros(k, bool)
        arx, arx_score = (None, math.inf) if n_linear == 0 else linear_start(
            fit_parts, hold_parts, cand, arx_cache
        )  # fmt: skip
        if arx is not None and cand.hidden >= records[0].n_out:
            models = _linear_members(models, arx, n_linear)
            linear[:n_linear] = True
        res = fit_records(models, search, hold_parts, training=training, epochs=first,
                          warm_start_epochs=warm_start_epochs, skip_warm_start=linear,
                          **train_kw)  # fmt: skip
        res = dataclasses.replace(res, models=_bounded(res.models, bounds))
        raw = _member_scores(res.models, k, hold_parts, search if guarded else None)
        flags = _stress_flags(res.models, k, stress)
        scores = _excluded(raw, flags)
        row = _row(cand, res, scores, time.perf_counter() - t0, hold_parts, search)
        row["linear_members"] = int(linear.sum())
        row["linear_orders"] = None if not linear.any() else [arx.na, arx.nb, arx.nk]
        row["linear_holdout_nrmse"] = arx_score if linear.any() else None
        row["best_linear"] = bool(linear[int(np.argmin(scores))])
        row["stress_excluded"] = int(flags.sum())
        table.append(row)
        trained.append((res, scores, linear))
        unexcluded.append(raw)
        _say(
            progress,
            f"  candidate {i + 1}/{len(grid)}: hidden {cand.hidden}, input delays "
            f"{list(cand.input_delays)}, feedback delays {list(cand.feedback_delays)}: score "
            f"best {row['score']:.4g} (hold-out NRMSE {row['holdout_nrmse']:.4g}, training "
            f"{row['train_nrmse']:.4g}), median {row['score_median']:.4g}"
            + (
                f"; {row['linear_members']} members from ARX {row['linear_orders']} (hold-out "
                f"NRMSE {arx_score:.4g}), best {'linear' if row['best_linear'] else 'random'}-"
                "initialised"
                if row["linear_members"]
                else ""
            )
            + (f"; {row['stress_excluded']} excluded by the stress run" if stress else "")
            + f" ({row['seconds']:.1f} s)",
        )
    stress_fallback = all(math.isinf(row["score"]) for row in table) and any(
        math.isfinite(v) for raw in unexcluded for v in raw
    )
    if stress_fallback:
        # every member left the stress band: then the stress run says nothing to choose by
        _say(progress, "  every member left the stress band on the stress run; choosing "
                       "among them all")  # fmt: skip
        trained = [(r, raw, lin) for (r, _, lin), raw in zip(trained, unexcluded, strict=True)]
        for i, (r, raw, lin) in enumerate(trained):
            keep = {key: table[i][key] for key in ("linear_members", "linear_orders",
                                                   "linear_holdout_nrmse", "seconds",
                                                   "stress_excluded")}  # fmt: skip
            table[i] = _row(grid[i], r, raw, keep["seconds"], hold_parts, search)
            table[i].update(keep, best_linear=bool(lin[int(np.argmin(raw))]))
    clock.mark("search")
    family = _initialisation_family(trained)
    if family is not None:
        # the table's rows then describe the members the choice is among
        for i, (r, sc, lin) in enumerate(trained):
            keep = lin if family["chosen"] == "linear" else ~lin
            sub = _restricted(sc, lin, family)
            if not keep.any():
                table[i].update(score=math.inf, score_median=math.inf)
                continue
            extra = {key: table[i][key] for key in ("linear_members", "linear_orders",
                                                    "linear_holdout_nrmse", "seconds",
                                                    "stress_excluded")}  # fmt: skip
            table[i] = _row(grid[i], r, sub, extra["seconds"], hold_parts, search)
            table[i].update(extra, score_median=float(np.median(np.asarray(sc)[keep])),
                            diverged=int(np.sum(~np.isfinite(np.asarray(sc)[keep]))))  # fmt: skip
            table[i]["best_linear"] = bool(lin[int(np.argmin(sub))])
        trained = [(r, _restricted(sc, lin, family), lin) for r, sc, lin in trained]
        _say(progress, f"  {family['chosen']}-initialised members kept (median score "
                       f"{family['linear_median']:.4g} linear, {family['random_median']:.4g} "
                       f"random, standard error of the difference {family['difference_se']:.2g}"
                       "); choosing among them")  # fmt: skip
    chosen = int(np.argmin([row["score"] for row in table]))
    if not math.isfinite(table[chosen]["score"]):
        raise RuntimeError("every member of every candidate diverged; check the data scaling.")
    res, scores, linear = trained[chosen]
    continued = None
    if epochs > first:
        # only the chosen candidate trains on to `epochs`, and only the better half of its
        # members: the ranking needs far fewer epochs than the final fit, and a member far
        # behind at the choice seldom becomes the best
        t0 = time.perf_counter()
        keep = np.argsort(scores)[: max(1, -(-k // 2))]
        _say(progress, f"  candidate {chosen + 1}: training its best {keep.size} members on to "
                       f"{epochs} epochs")  # fmt: skip
        sub = jax.tree_util.tree_map(lambda a: a[keep], res.models)
        more = fit_records(sub, search, hold_parts, training="closed", epochs=epochs - first,
                           **train_kw, progress=progress)  # fmt: skip
        more = dataclasses.replace(more, models=_bounded(more.models, bounds))
        new_scores = _member_scores(more.models, keep.size, hold_parts, search if guarded else None)
        if not stress_fallback:
            new_scores = _excluded(new_scores, _stress_flags(more.models, keep.size, stress))
        # a member keeps its searched iterate where training on did not lower its hold-out error
        old_scores = [scores[i] for i in keep]
        better = np.asarray(new_scores) <= np.asarray(old_scores)
        pick = lambda a, b: jnp.where(better.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        res = dataclasses.replace(
            more,
            models=jax.tree_util.tree_map(pick, more.models, sub),
            gamma=None if more.gamma is None else np.where(better, more.gamma, res.gamma[keep]),
            decay=np.where(better, more.decay, res.decay[keep]),
        )
        scores = [min(a, b) for a, b in zip(new_scores, old_scores, strict=True)]
        linear = linear[keep]
        continued = _row(grid[chosen], res, scores, time.perf_counter() - t0, hold_parts, search)
        _say(
            progress,
            f"    score best {continued['score']:.4g} (hold-out NRMSE "
            f"{continued['holdout_nrmse']:.4g}) ({continued['seconds']:.1f} s)",
        )
    clock.mark("continued")
    j = int(np.argmin(scores))
    model = _member(res.models, j)
    from_linear = bool(linear[j])
    chosen_committee = None
    if committee > 1 and n_search == n_fit:
        # scored exactly as the members were: guarded hold-out error, and the stress run
        kept = np.asarray(scores)[np.isfinite(scores)]
        width = min(committee, kept.size)
        top = np.argsort(scores)[:width]
        sub = jax.tree_util.tree_map(lambda a: a[top], res.models)
        judge = (lambda net: _guarded_score(net, search, hold_parts)) if guarded else (
            lambda net: _score(net, hold_parts))  # fmt: skip
        model, size, tried = _committee_choice(sub, [scores[i] for i in top], judge,
                                               None if stress_fallback else stress)  # fmt: skip
        chosen_committee = {"size": size, "scores": tried}
        from_linear = bool(linear[top[0]]) if size == 1 else bool(np.all(linear[top[:size]]))
        _say(progress, f"  committee of the best {size} member(s) chosen (scores by size: "
                       + ", ".join(f"{v:.4g}" for v in tried) + ")")  # fmt: skip
    refined = False
    if n_search < n_fit and refine_epochs > 0:
        _say(progress, f"  refining candidate {chosen + 1} on all {n_fit} training samples")
        stacked = jax.tree_util.tree_map(lambda a: a[None], model)
        res = fit_records(stacked, fit_parts, hold_parts, training="closed",
                          epochs=refine_epochs, **train_kw, progress=progress)  # fmt: skip
        cand_model = _bounded(_member(res.models, 0), bounds)
        # judged by the hold-out error alone: the guard would weigh the chosen model's error
        # on training samples outside its search window, which it never saw, and it accepted
        # a refinement that raised the hold-out error (Silverbox-like stand-in: 0.22 -> 0.38)
        better = _score(cand_model, hold_parts) <= _score(model, hold_parts)
        if better and not stress_fallback and stress is not None:
            # the refined network must pass the stress run on the whole training part too
            better = not _leaves_bounds(cand_model, _stress_records(fit_parts), band)
        if better:  # kept where it helped
            model, refined = cand_model, True
    clock.mark("refined")
    parts = {"train": fit_parts, "holdout": hold_parts}
    if tests is not None:
        parts["validation"] = tests
    settings = {
        "holdout": holdout,
        "hidden": [int(h) for h in hidden],
        "orders": [list(map(int, o)) for o in orders],
        "ensemble": k,
        "epochs": epochs,
        "search_epochs": first,
        "continued": continued,
        "max_fail": max_fail,
        "search_samples": search_samples,
        "refine_epochs": refine_epochs,
        "refined": refined,
        "seed": seed,
        "training": (
            "series-parallel warm start, then closed loop (simulation error)"
            if training == "open-closed"
            else "closed loop (simulation error)"
        )
        + ", Levenberg-Marquardt, every record from its own initial window",
        "regularisation": regularisation,
        "warm_start_epochs": warm_start_epochs,
        "initial_window": window_length(model),
        "criterion": criterion,
        "linear_init": linear_init,
        "initialisation": family,
        "chosen_from_linear": from_linear,
        "output_margin": output_margin,
        "output_bounds": None if bounds is None else [list(b) for b in bounds],
        "stress_fallback": stress_fallback,
        "committee": committee,
        "chosen_committee": chosen_committee,
        "selection": (
            "smallest score of any member: the hold-out free-run NRMSE (mean over outputs), or "
            "the NRMSE on the records it trained on where that is larger"
            if guarded
            else "smallest hold-out free-run NRMSE (mean over outputs) of any member"
        ),
        "input_scaling": [list(v) for v in in_scale],
        "output_scaling": [list(v) for v in out_scale],
        "dt": records[0].dt,
        "input_names": list(records[0].input_names),
        "output_names": list(records[0].output_names),
    }
    metrics = _all_metrics(model, parts)
    scored = tests if tests is not None else hold_parts
    baseline = linear_baseline(fit_parts, hold_parts, scored, arx_cache)
    if baseline is not None:
        metrics["linear_baseline"] = baseline
    return Identification(
        model=model,
        candidates=table,
        chosen=chosen,
        metrics=metrics,
        settings=settings,
        seconds=time.perf_counter() - t_start,
        stages=clock.mark("scoring"),
    )
