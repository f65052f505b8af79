"""identify(): normalisation, hold-out selection, candidate table, metrics, bad input."""

import math

import numpy as np
import pytest
from helpers import first_order_plant, load_example

import jaxdrn
from jaxdrn._identify import candidate_grid


def _plant(q, seed, y0=-2.0, noise=0.01):
    """A nonlinear first-order plant started away from rest, with sensor noise."""
    return first_order_plant(q, seed, y0, noise, input_names="v", output_names="x")


# The same shapes as tests/test_cli.py's run (400 samples, hidden 3, orders (2, 2), 2 members), so
# the compiled training programs are shared within one pytest process.
SMALL = dict(hidden=(3,), orders=((2, 2),), ensemble=2, epochs=15)


@pytest.mark.slow  # the CLI test runs the same path by default
def test_identify_one_candidate():
    train, test = _plant(400, 0), _plant(300, 1, y0=2.5)
    res = jaxdrn.identify(train, validation=test, **SMALL)
    assert isinstance(res.model, jaxdrn.DRN) and len(res.candidates) == 1 and res.chosen == 0
    assert res.model.input_delays == (0, 1) and res.model.feedback_delays == (1, 2)
    # normalisation from the training part only (the hold-out's last 20 % excluded)
    fit_part = train.split(0.8)[0]
    (_, u_sc), (y_off, y_sc) = res.model.input_scaling, res.model.output_scaling
    assert y_off[0] == pytest.approx(fit_part.y.mean()) and y_sc[0] == pytest.approx(
        fit_part.y.std()
    )
    assert u_sc[0] == pytest.approx(fit_part.u.std())
    assert res.metrics["validation"]["free_run"]["fit"][0] > 60.0


@pytest.fixture(scope="module")
def result():
    train, test = _plant(400, 0), _plant(300, 1, y0=2.5)
    res = jaxdrn.identify(
        train, validation=test, hidden=(3,), orders=((1, 1), (2, 2)), ensemble=2, epochs=40
    )
    return res, train, test


@pytest.mark.slow
def test_identify_result(result):
    res, train, test = result
    assert isinstance(res.model, jaxdrn.DRN) and len(res.candidates) == 2
    scores = [c["score"] for c in res.candidates]
    assert res.chosen == int(np.argmin(scores))
    assert res.candidates[0]["input_delays"] == [0]
    assert res.candidates[1]["feedback_delays"] == [1, 2]
    # the reported hold-out score is the chosen model's free-run NRMSE on the hold-out part
    # (after the chosen candidate trained on from search_epochs to epochs)
    hold = train.split(0.8)[1]
    nrmse = jaxdrn.prediction_metrics(res.model, hold, math.inf)["nrmse"][0]
    final = res.settings["continued"]
    assert final is not None and res.settings["search_epochs"] == 30
    assert final["holdout_nrmse"] == pytest.approx(float(nrmse), rel=1e-6)
    assert final["score"] <= res.candidates[res.chosen]["score"]
    assert set(res.metrics) - {"linear_baseline"} == {"train", "holdout", "validation"}
    val = res.metrics["validation"]["free_run"]
    assert set(val) == {"rmse", "nrmse", "fit"} and len(val["fit"]) == 1
    # the test record starts far from rest (y0 = 2.5, the input keeps |y| < 2.7) and still fits
    assert val["fit"][0] > 75.0, val
    assert res.settings["initial_window"] == jaxdrn._predict.window_length(res.model)
    assert "chosen" in res.table()


@pytest.mark.slow  # ~11 s: the continuation compiles a one-member program
def test_only_the_chosen_candidate_trains_on():
    # SMALL's shapes (compiled programs shared with the CLI test), 5 search epochs then 15
    train = _plant(400, 0)
    res = jaxdrn.identify(train, **{**SMALL, "search_epochs": 5})
    row, final = res.candidates[res.chosen], res.settings["continued"]
    assert res.settings["search_epochs"] == 5 and row["epochs"] <= 5
    assert final is not None and final["score"] <= row["score"]
    # the delivered model is the best member after training on, by the hold-out error
    hold = train.split(0.8)[1]
    nrmse = jaxdrn.prediction_metrics(res.model, hold, math.inf)["nrmse"][0]
    assert final["holdout_nrmse"] == pytest.approx(float(nrmse), rel=1e-6)
    assert res.metrics["holdout"]["free_run"]["nrmse"][0] == pytest.approx(float(nrmse))
    assert set(res.stages) == {"search", "continued", "refined", "scoring"}
    assert all(v["wall"] >= 0 and v["cpu"] >= 0 for v in res.stages.values())


def test_normalisation_constant_channel():
    r = jaxdrn.IOData(np.ones((10, 2)) * [1.0, 2.0], np.arange(10.0), 1.0)
    (off, sc), (yoff, ysc) = jaxdrn.normalisation(r)
    assert off == (1.0, 2.0) and sc == (1.0, 1.0)
    assert yoff[0] == pytest.approx(4.5) and ysc[0] == pytest.approx(np.arange(10.0).std())


def test_identify_bad_input():
    r = _plant(100, 0)
    with pytest.raises(ValueError, match="too few"):
        jaxdrn.identify(_plant(20, 0), orders=((3, 3),))
    with pytest.raises(ValueError, match="pairs"):
        candidate_grid((3,), (3,))
    with pytest.raises(ValueError, match="empty"):
        candidate_grid((), ((1, 1),))
    with pytest.raises(TypeError, match="hidden"):
        candidate_grid((2.5,), ((1, 1),))
    with pytest.raises(ValueError, match="channels"):
        jaxdrn.identify(r, validation=jaxdrn.IOData(np.zeros((50, 2)), np.zeros(50), 0.1))
    with pytest.raises(TypeError, match="IOData"):
        jaxdrn.identify(np.zeros(10))
    with pytest.raises(ValueError, match="ensemble"):
        jaxdrn.identify(r, ensemble=0)
    with pytest.raises(ValueError, match="search_epochs"):
        jaxdrn.identify(r, search_epochs=0)
    with pytest.raises(ValueError, match="holdout"):
        jaxdrn.identify(r, holdout=0.0)
    with pytest.raises(TypeError, match="holdout"):
        jaxdrn.identify(r, holdout="0.2")
    with pytest.raises(ValueError, match="criterion"):
        jaxdrn.identify(r, criterion="test")
    with pytest.raises(ValueError, match="linear_init"):
        jaxdrn.identify(r, linear_init=1.5)
    with pytest.raises(TypeError, match="linear_init"):
        jaxdrn.identify(r, linear_init=True)


def test_linear_start_tries_every_order_the_delays_hold():
    from jaxdrn._identify import Candidate, _arx_holdout_score, linear_start

    fit_part, hold = _plant(400, 0).split(0.8)
    cache = {}
    arx, score = linear_start([fit_part], [hold], Candidate(3, 2, 2), cache)
    # na <= 2 fed-back outputs, input delays nk..nk+nb-1 within 0..1
    want = {(na, nb, nk) for na in (1, 2) for nk in (0, 1) for nb in range(1, 3 - nk)}
    assert set(cache) == want
    assert score == min(s for _, s in cache.values()) and math.isfinite(score)
    assert arx.na <= 2 and arx.nk + arx.nb <= 2
    assert score == pytest.approx(_arx_holdout_score(arx, [hold]), rel=1e-12)
    # the cache is reused: a smaller candidate's orders are a subset, nothing is refitted
    again, _ = linear_start([fit_part], [hold], Candidate(5, 1, 1), cache)
    assert set(cache) == want and again is cache[(again.na, again.nb, again.nk)][0]


@pytest.fixture(scope="module")
def example_run(tmp_path_factory):
    # examples/identify_measured.py --quick: synthetic robot logs with sensor noise, starting in
    # mid-motion, through read_csv, identify (5 search epochs, then the chosen candidate trains
    # on to 10), prediction metrics, residual tests and plots
    tmp_path = tmp_path_factory.mktemp("identify_measured")
    return load_example("identify_measured").main(["--quick", "--out", str(tmp_path)]), tmp_path


def test_example_identify_measured(example_run):
    res, tmp_path = example_run
    for name in ("train.csv", "test.csv", "model.jaxdrn", "compare.png", "residuals.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    first = np.loadtxt(tmp_path / "train.csv", delimiter=",", skiprows=1, max_rows=1)
    assert np.all(np.abs(first[3:]) > 1e-3)  # the record does not start at rest (theta != 0)
    fit = res.metrics["validation"]["free_run"]["fit"]
    assert len(fit) == 2 and min(fit) > 0.0, fit


def test_search_then_continue(example_run):
    # the continuation path, on the example's run (one member, so training on reuses the
    # search's compiled program): the search, then the chosen member trained on, kept where it
    # lowered the score
    res, tmp_path = example_run
    row, final = res.candidates[res.chosen], res.settings["continued"]
    assert res.settings["search_epochs"] == 5 and row["epochs"] <= 5
    assert final is not None and final["score"] <= row["score"]
    train = jaxdrn.read_csv(tmp_path / "train.csv", input="p1,p2", output="theta1,theta2", time="t")
    fit_part, hold = train.split(0.8)
    nrmse = lambda part: float(np.mean(jaxdrn.prediction_metrics(res.model, part)["nrmse"]))
    # the delivered model is the best member after training on; the row holds its own scores
    assert final["holdout_nrmse"] == pytest.approx(nrmse(hold), rel=1e-6)
    assert final["train_nrmse"] == pytest.approx(nrmse(fit_part), rel=1e-6)
    # the guarded score: the hold-out error, or the training error where that is larger
    assert final["score"] == pytest.approx(max(nrmse(hold), nrmse(fit_part)), rel=1e-6)
    assert res.settings["criterion"] == "guarded" and res.settings["continued"] == final
    # the delivered network saturates at the training records' range widened by half of it,
    # as the settings say; the stress run excluded no member of this well-behaved plant
    assert res.model.output_bounds == jaxdrn.output_bounds(train, res.settings["output_margin"])
    assert res.settings["output_bounds"] == [list(b) for b in res.model.output_bounds]
    assert not res.settings["stress_fallback"] and row["stress_excluded"] == 0
    # the linear initialisation: the example's one member starts from the best ARX model
    k = res.settings["ensemble"]
    assert row["linear_members"] == round(res.settings["linear_init"] * k)
    if row["linear_members"]:
        assert len(row["linear_orders"]) == 3 and row["linear_holdout_nrmse"] > 0


def test_linear_baseline_when_arx_is_available():
    pytest.importorskip("jaxdrn._arx")  # the ARX module lands on another branch
    from jaxdrn._identify import linear_baseline

    train, test = _plant(400, 0), _plant(300, 1, y0=2.5)
    fit_part, hold = train.split(0.8)
    base = linear_baseline([fit_part], [hold], [test])
    assert len(base["orders"]) == 3 and len(base["free_run"]["fit"]) == 1
    assert 0.0 < base["free_run"]["fit"][0] < 100.0


def test_initialisation_family_by_median_and_margin():
    from jaxdrn._identify import _initialisation_family, _restricted

    lin = np.array([True, True, False, False])
    # the random family has the single best member (0.1) but the worse median: linear wins
    trained = [(None, [0.3, 0.35, 0.1, 0.9], lin), (None, [0.32, 0.4, 0.8, 0.7], lin)]
    fam = _initialisation_family(trained)
    assert fam["chosen"] == "linear"
    assert fam["linear_median"] == pytest.approx(np.median([0.3, 0.35, 0.32, 0.4]))
    assert _restricted(trained[0][1], lin, fam) == [0.3, 0.35, math.inf, math.inf]
    # diverged linear members (inf) lose to finite random ones
    fam2 = _initialisation_family([(None, [math.inf, math.inf, 0.5, 0.6], lin)])
    assert fam2["chosen"] == "random"
    # a lower random median within two standard errors of the difference keeps the linear
    # family; one lower by far more picks the random family
    lin6 = np.array([True] * 6 + [False] * 6)
    spread = [0.30, 0.35, 0.40, 0.45, 0.50, 0.55]
    close = _initialisation_family([(None, spread + [s - 0.05 for s in spread], lin6)])
    assert close["random_median"] < close["linear_median"] and close["chosen"] == "linear"
    assert close["linear_median"] - close["random_median"] < 2 * close["difference_se"]
    far = _initialisation_family([(None, spread + [s - 0.25 for s in spread], lin6)])
    assert far["chosen"] == "random"
    assert far["linear_median"] - far["random_median"] > 2 * far["difference_se"] > 0
    # the margin is a parameter: at zero it is the plain lower median
    assert _initialisation_family([(None, spread + [s - 0.05 for s in spread], lin6)],
                                  margin=0.0)["chosen"] == "random"  # fmt: skip
    # one family only: no choice to make
    assert _initialisation_family([(None, [0.1, 0.2], np.array([False, False]))]) is None
    assert _initialisation_family([(None, [0.1, 0.2], np.array([True, True]))]) is None


def test_linear_baseline_chooses_as_the_linear_starts_do():
    # the reported best ARX is chosen by the linear starts' hold-out score (free run from each
    # hold-out record's own initial window), over the whole grid, and reuses their fits
    from jaxdrn._identify import ARX_ORDERS, Candidate, linear_baseline, linear_start

    fit_part, hold = _plant(400, 0, y0=2.0).split(0.8)
    cache = {}
    linear_start([fit_part], [hold], Candidate(3, 2, 2), cache)
    shared = {key: value[0] for key, value in cache.items()}
    base = linear_baseline([fit_part], [hold], [hold], cache)
    assert set(cache) == set(ARX_ORDERS)
    assert all(cache[key][0] is model for key, model in shared.items())  # not refitted
    best = min(cache, key=lambda key: cache[key][1])
    assert tuple(base["orders"]) == best


def test_arx_free_run_matches_simulate_from_the_window():
    # the host (NumPy) free run the ARX scores use is ARX.simulate from the record's own window
    from jaxdrn._identify import _arx_free_run

    record = _plant(120, 3, y0=1.5)
    for na, nb, nk in ((2, 2, 0), (1, 3, 1), (3, 1, 1)):
        arx = jaxdrn.fit_arx(record.u, record.y, na=na, nb=nb, nk=nk, intercept=True)
        h = max(na, nk + nb - 1, 1)
        y_init = record.y[h - na : h][::-1]
        u_init = record.u[h - (nk + nb - 1) : h][::-1] if nk + nb > 1 else None
        want = np.asarray(arx.simulate(record.u[h:], y_init=y_init, u_init=u_init))
        measured, sim = _arx_free_run(arx, record)
        np.testing.assert_array_equal(measured, record.y[h:])
        np.testing.assert_allclose(sim, want.reshape(sim.shape), rtol=1e-5, atol=1e-6)


def test_linear_start_skips_only_too_short_records():
    # "too few samples for these orders" skips an order; any other bad input raises
    from jaxdrn._arx import fit_arx_or_none
    from jaxdrn._identify import Candidate, linear_start

    fit_part, hold = _plant(200, 0).split(0.8)
    _, score = linear_start([fit_part.segment(0, 3)], [hold], Candidate(3, 3, 3))
    assert score == math.inf  # every order needs more rows than 3 samples give
    assert fit_arx_or_none(fit_part.u[:3], fit_part.y[:3], na=2, nb=2, nk=0, intercept=True) is None
    with pytest.raises(ValueError, match="experiments"):
        fit_arx_or_none([fit_part.u, fit_part.u], [fit_part.y], na=1, nb=1, nk=0, intercept=True)


# --------------------------------------------------------------------------------------------------
# output bounds and the stress run: a free run must not leave the region the training data spans


def _corner_network(offset: float) -> jaxdrn.DRN:
    """A one-input DRN c(t) = u(t) + 0.9 c(t-1) + 2 (1 + tanh(c(t-1) - offset)): near-linear and
    stable for c well below `offset`, with a second, far equilibrium (c ~ 40) beyond it (the
    runaway seen on a measured buck converter: stable along the training records, drifting off
    where a new record of the same kind lingered)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    net = jaxdrn.DRN(2, key=jax.random.PRNGKey(0), input_delays=(0,), feedback_delays=(1,))
    eps = 1e-3  # neuron 0 stays in tanh's linear range: 1/eps tanh(eps (u + 0.9 c)) ~ u + 0.9 c
    return eqx.tree_at(
        lambda d: (d.w1, d.w3, d.b1, d.w2, d.b2),
        net,
        (
            jnp.array([[eps], [0.0]]),
            jnp.array([[0.9 * eps], [1.0]]),
            jnp.array([0.0, -offset]),
            jnp.array([1.0 / eps, 2.0]),
            jnp.array(2.0),
        ),
    )


def _records_for_the_corner_network():
    rng = np.random.default_rng(0)
    net = _corner_network(4.0)
    u_train = np.repeat(rng.uniform(-0.1, 0.1, 30), 20)  # levels that keep c within about +-1
    # the test record steps the input to 0.35: its equilibrium (c ~ 3.8) lies past the corner
    u_test = np.concatenate([np.repeat(rng.uniform(-0.1, 0.1, 10), 20), np.full(200, 0.35)])
    y_train = np.asarray(net(u_train))
    return net, jaxdrn.IOData(u_train, y_train, 1.0), jaxdrn.IOData(u_test, np.zeros(400), 1.0)


def test_output_bounds_stop_a_runaway_on_new_input():
    net, train, test = _records_for_the_corner_network()
    bounds = jaxdrn.output_bounds(train)
    low, high = train.y.min(), train.y.max()
    assert bounds == ((low - 0.5 * (high - low),), (high + 0.5 * (high - low),))
    free = np.asarray(net(test.u))
    assert free.max() > 30.0  # without bounds the free run runs off to the far equilibrium
    bounded = net.with_output_bounds(bounds)
    sim = np.asarray(bounded(test.u))
    assert sim.max() <= bounds[1][0] + 1e-12 and sim.min() >= bounds[0][0] - 1e-12
    # where the bounds do not bind, the bounded network is the network
    np.testing.assert_array_equal(np.asarray(bounded(train.u)), np.asarray(net(train.u)))
    for k in (1, 5, math.inf):  # k-step and one-step predictions saturate as the free run does
        pred = jaxdrn.predict(bounded, jaxdrn.IOData(test.u, free, 1.0), k).y
        assert pred.max() <= bounds[1][0] + 1e-12, k
    assert net.output_bounds is None and bounded.w1 is net.w1  # a copy sharing the weights


def test_stress_run_flags_an_unstable_corner():
    from jaxdrn._drn import stack_drns
    from jaxdrn._identify import STRESS_MARGIN, _leaves_bounds, _stress_flags, _stress_records

    _, train, _ = _records_for_the_corner_network()
    bounds = jaxdrn.output_bounds(train)
    band = jaxdrn.output_bounds(train, STRESS_MARGIN)  # identify's stress band, wider
    stress = _stress_records([train])
    # the record played twice, then the 3 x 3 holds of input and output quantiles
    assert len(stress) == 1 + 9 and stress[0].n_samples == 2 * train.n_samples
    assert not _leaves_bounds(_corner_network(4.0).with_output_bounds(bounds), stress, band)
    # the corner moved inside the training range: holding the largest input from the largest
    # output runs away, though the network never left the range on the training record itself
    inside = _corner_network(3.5)
    on_train = np.asarray(inside(train.u))
    assert bounds[0][0] < on_train.min() and on_train.max() < bounds[1][0]
    assert _leaves_bounds(inside.with_output_bounds(bounds), stress, band)
    both = stack_drns([_corner_network(4.0), inside]).with_output_bounds(bounds)
    assert _stress_flags(both, 2, (stress, band)).tolist() == [False, True]


def test_output_bounds_bad_input():
    net = _corner_network(4.0)
    with pytest.raises(ValueError, match="output_bounds"):
        jaxdrn.DRN(2, key=np.zeros(2, np.uint32), output_bounds=(1.0, 0.0))
    with pytest.raises(ValueError, match="bounds"):
        net.with_output_bounds((np.nan, 1.0))
    with pytest.raises(ValueError, match="bounds"):
        net.with_output_bounds((0.0,))
    r = _plant(100, 0)
    with pytest.raises(ValueError, match="output_margin"):
        jaxdrn.identify(r, output_margin=-0.1)
    with pytest.raises(TypeError, match="output_margin"):
        jaxdrn.identify(r, output_margin="0.5")
    with pytest.raises(ValueError, match="output_margin"):
        jaxdrn.output_bounds(r, math.inf)


# committees: the delivered network as the average of the chosen candidate's best members


def _members(k=3, n_in=2, n_out=2, seed=1):
    import jax

    from jaxdrn._ensemble import init_ensemble

    scaling = lambda n, offset, scale: ((offset,) * n, (scale,) * n)
    return init_ensemble(
        jax.random.split(jax.random.PRNGKey(seed), k), 4, n_in=n_in, n_out=n_out,
        input_scaling=scaling(n_in, 0.1, 1.5), output_scaling=scaling(n_out, 0.3, 2.0),
    )  # fmt: skip


def _member(models, i):
    import jax

    return jax.tree_util.tree_map(lambda a: a[i], models)


def test_committee_network_averages_the_members():
    from jaxdrn._identify import committee_network

    n_out = 2
    models = _members(n_out=n_out)
    rng = np.random.default_rng(0)
    rec = jaxdrn.IOData(rng.normal(size=(60, 2)), rng.normal(size=(60, n_out)), 0.1)
    net = committee_network([_member(models, i) for i in range(3)])
    assert net.hidden == 12 and net.input_delays == (0, 1) and net.n_out == n_out
    # one step ahead every member sees the measured past: the committee is their mean
    one = np.mean([jaxdrn.predict(_member(models, i), rec, 1).y for i in range(3)], axis=0)
    np.testing.assert_allclose(jaxdrn.predict(net, rec, 1).y, one, rtol=0, atol=1e-12)
    # in free run it feeds back its own mean, not each member's own output
    free = np.mean([jaxdrn.predict(_member(models, i), rec, math.inf).y for i in range(3)], axis=0)
    assert np.max(np.abs(jaxdrn.predict(net, rec, math.inf).y - free)) > 1e-3
    # a stacked ensemble is taken whole; a committee of one is that member
    stacked = committee_network(models)
    np.testing.assert_array_equal(np.asarray(stacked.w2), np.asarray(net.w2))
    single = committee_network([_member(models, 1)])
    np.testing.assert_array_equal(
        jaxdrn.predict(single, rec).y, jaxdrn.predict(_member(models, 1), rec).y
    )
    # the members' output bounds are the committee's
    box = ((-1.0,) * n_out, (1.0,) * n_out)
    bounded = committee_network([_member(models, i).with_output_bounds(box) for i in range(2)])
    assert bounded.output_bounds == box


def test_committee_network_bad_input():
    from jaxdrn._identify import committee_network

    models = _members()
    other = _member(_members(k=1, n_out=1), 0)
    with pytest.raises(ValueError, match="members"):
        committee_network([_member(models, 0), other])
    with pytest.raises(TypeError, match="members"):
        committee_network([])
    with pytest.raises(ValueError, match="committee"):
        jaxdrn.identify(_plant(100, 0), committee=0)


def test_committee_choice_keeps_what_scores_lowest():
    from jaxdrn._identify import _committee_choice

    models = _members(k=4, n_in=1, n_out=1)  # one output: w2 is a vector, b2 a scalar
    scores = [0.3, 0.1, math.inf, 0.2]  # member 2 diverged: never part of a committee
    # a score that prefers larger networks: the committee of every finite member wins
    net, size, tried = _committee_choice(models, scores, lambda n: 1.0 / n.hidden)
    assert size == 3 and net.hidden == 12 and tried == [0.1, 1 / 8, 1 / 12]
    # a score no committee beats: the best single member, unchanged
    net, size, tried = _committee_choice(models, scores, lambda n: 0.5)
    assert size == 1 and tried == [0.1, 0.5, 0.5]
    np.testing.assert_array_equal(np.asarray(net.w1), np.asarray(_member(models, 1).w1))


@pytest.mark.slow  # compiles a 4-member search and a 6-neuron committee
def test_identify_committee_is_scored_like_a_member():
    train = _plant(400, 0)
    res = jaxdrn.identify(train, **{**SMALL, "ensemble": 4}, committee=2)
    chosen = res.settings["chosen_committee"]
    assert res.settings["committee"] == 2 and len(chosen["scores"]) == 2
    size = chosen["size"]
    assert chosen["scores"][size - 1] == min(chosen["scores"])
    assert res.model.hidden == size * 3
    fit_part, hold = train.split(0.8)
    nrmse = lambda part: float(np.mean(jaxdrn.prediction_metrics(res.model, part)["nrmse"]))
    assert min(chosen["scores"]) == pytest.approx(max(nrmse(hold), nrmse(fit_part)), rel=1e-6)
    assert jaxdrn.identify(train, **SMALL).settings["chosen_committee"] is None  # default: off
