"""The main job (examples/reproduce_paper.py) end to end in its --quick form, and its parts."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxdrn

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "reproduce_paper.py"
CLASSES = ("aprbs", "steps", "multisine", "chirp")


def _load():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    results = _load().main(["--quick", "--seeds", "2", "--out", str(out), "--no-plots"])
    return out, results


def test_quick_run_writes_finite_outputs(quick):
    out, results = quick
    for name in ("metrics.json", "tables.md", "results.md", "drn1.eqx", "drn2_paper.eqx"):
        assert (out / name).stat().st_size > 0, name
    written = json.loads((out / "metrics.json").read_text())
    assert written.keys() == results.keys()
    for net in ("drn1", "drn2"):
        for record in ("train", "stopping", "validation", "steps", "multisine", "chirp"):
            entry = written[net][record]
            for k in ("fit", "nrmse", "rmse"):
                assert math.isfinite(entry[k]), (net, record, k)
            assert entry["fit"] == pytest.approx(100 * (1 - entry["nrmse"]))
    assert written["settings"]["n_train"] == 200 and written["settings"]["quick"]
    assert written["environment"]["jax"]
    tables = (out / "tables.md").read_text()
    assert tables.count("| 10 |") == 2  # the paper's m = 10, one table per joint
    assert tables.count("| 8 |") == 4  # the default's m = 8 (its last rows), and rows 8 of m = 10
    assert tables.count("| 9 |") == 2  # rows 9 of m = 10 only


def test_records_are_disjoint_in_time(quick):
    _, results = quick
    s = results["settings"]
    assert {"train", "stopping", "validation", "steps", "multisine", "chirp"} <= set(s["records"])
    spans = []
    for recs in s["records_by_seed"]:
        for r in recs.values():
            # each record is preceded by its own settling time, which must not overlap either
            spans.append((r["t0"] - s["settle_samples"] * s["dt"], r["t0"] + r["n"] * s["dt"]))
    spans.sort()
    assert all(a[1] <= b[0] + 1e-9 for a, b in zip(spans, spans[1:], strict=False))
    assert len(spans) == 2 * len(s["records"])


def test_robustness_blocks_have_the_issue_layout(quick):
    _, results = quick
    for block in ("robustness", "robustness_paper", "robustness_arx"):
        for net in ("drn1", "drn2"):
            assert set(results[block][net]) == set(CLASSES)
            for cls in CLASSES:
                e = results[block][net][cls]
                assert len(e["fit"]) == len(e["reference"]) == 2
                assert e["mean"] == pytest.approx(np.mean(e["fit"]))
                assert e["std"] == pytest.approx(np.std(e["fit"], ddof=1))
    # the reference does not depend on the model: every block carries the same one
    ref = results["robustness"]["drn1"]["chirp"]["reference"]
    assert results["robustness_paper"]["drn1"]["chirp"]["reference"] == ref
    # the reference plant is close to the plant on the APRBS record (payload mean, no disturbance)
    assert min(results["robustness"]["drn2"]["aprbs"]["reference"]) > 90.0
    assert "reference" in (Path(quick[0]) / "results.md").read_text()


def test_paper_tables_are_self_oscillating(quick):
    _, results = quick
    for net in ("drn1", "drn2"):
        p = results["paper_tables"][net]
        assert p["constant_input_periods"] and p["constant_input_periods"][0] == 2
        assert p["amplitude_range"][0] > 1.0  # a sustained oscillation, never a fixed point
        assert p["validation_fit"] < 0


def test_design_signal_shares_and_parse():
    mod = _load()
    design = mod.parse_design("aprbs:3+chirp")
    assert design == (("aprbs", 0.75), ("chirp", 0.25))
    u = np.asarray(mod.design_signal(design, __import__("jax").random.key(0), 200))
    assert u.shape == (200, 2) and np.max(np.abs(u)) <= 9.0 + 1e-12
    with pytest.raises(ValueError, match="unknown class"):
        mod.parse_design("aprbs+sawtooth")


def test_bad_option_is_named(capsys):
    mod = _load()
    with pytest.raises(SystemExit):
        mod.parse_args(["--members", "0"])
    assert "--members" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        mod.parse_args(["--design", "aprbs:-1"])
    assert "--design" in capsys.readouterr().err


def test_pservo_is_the_default_servo_by_its_name():
    p, pd = jaxdrn.PServo(), jaxdrn.PDServo()
    assert isinstance(p, jaxdrn.PDServo)
    np.testing.assert_array_equal(np.asarray(p.kd), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(p.kp), np.asarray(pd.kp))
    assert float(p.ref_scale) == float(pd.ref_scale)
    with pytest.raises(ValueError, match="kp"):
        jaxdrn.PServo(kp=-1.0)


def test_training_options_parse_and_bad_ones_are_named(capsys):
    mod = _load()
    args = mod.parse_args(
        ["--input-delays", "0,1,2", "--feedback-delays", "1,2,3", "--regularisation", "bayes"]
        + ["--training", "open-closed", "--committee", "3"]
    )
    cfg = args.config
    assert cfg.input_delays == (0, 1, 2) and cfg.feedback_delays == (1, 2, 3)
    assert (cfg.regularisation, cfg.training, cfg.committee) == ("bayes", "open-closed", 3)
    assert "a committee of the 3 DRNs ranked best" in cfg.describe()
    assert mod.parse_args(["--regularisation", "1e-3"]).config.regularisation == 1e-3
    # the default's warm start is LM: another method trains the default closed loop only
    assert mod.parse_args([]).config.training == "open-closed"
    assert mod.parse_args(["--method", "adam"]).config.training == "closed"
    assert mod.parse_args(["--seeds", "2", "--first-seed", "5"]).seed_list == [5, 6]
    # the default ranks on selection records of all four classes; none leaves the stopping record
    assert mod.parse_args([]).config.selection == CLASSES
    none = mod.parse_args(["--selection", "none", "--rank", "stopping", "--early-stop", "stopping"])
    assert (none.config.selection, none.config.rank, none.config.early_stop) == (
        (),
        "stopping",
        "stopping",
    )
    # the default: at most 100 warm-start epochs, one DRN per joint ranked by the mean gap
    default = mod.parse_args([]).config
    assert (default.warm_epochs, default.committee, default.rank) == (100, 1, "mean-gap")
    picked = mod.parse_args(["--warm-epochs", "20", "--selection", "steps,swing"]).config
    assert (picked.warm_epochs, picked.selection) == (20, ("steps", "swing"))
    # the paper's configuration keeps 16 members whatever the default's ensemble size
    assert mod.parse_args([]).paper_config.members == 16
    assert mod.parse_args(["--members", "4"]).paper_config.members == 4
    for bad, flag in (
        (["--committee", "65"], "--committee"),  # more than the 64 members
        (["--selection", "aprbs,sawtooth"], "--selection"),
        (["--selection", "aprbs,aprbs"], "--selection"),
        (["--early-stop", "all", "--method", "adam"], "--early-stop"),
        (["--regularisation", "-1"], "--regularisation"),
        (["--feedback-delays", "0,1"], "--feedback-delays"),
        (["--input-delays", "a"], "--input-delays"),
        (["--regularisation", "bayes", "--method", "adam"], "--regularisation"),
        (["--training", "open-closed", "--gradient", "bptt"], "--training"),
        (["--first-seed", "5"], "--first-seed"),  # without --seeds
        (["--warm-epochs", "-1"], "--warm-epochs"),
        (["--selection", "saprbs"], "--selection"),  # only swing of the training classes
    ):
        with pytest.raises(SystemExit):
            mod.parse_args(bad)
        assert flag in capsys.readouterr().err, bad


def test_committee_prediction_is_the_members_mean():
    import jax

    mod = _load()
    cfg = mod.BEST
    members = jaxdrn.init_ensemble(jax.random.split(jax.random.key(1), 3), 3, n_in=1, n_out=1)
    nets = {"drn1": members, "drn2": jax.tree_util.tree_map(lambda a: a[:1], members)}
    u = np.asarray(jax.random.uniform(jax.random.key(2), (30, 2), minval=-1.0, maxval=1.0))
    out = mod.predict_config(cfg, nets, u)
    # each member alone (the script's jitted run: one compilation for all three)
    member = lambda i: jax.tree_util.tree_map(lambda a: a[i], members)
    single = [np.asarray(mod._run(member(i), u[:, 0])) for i in range(3)]
    np.testing.assert_allclose(out[:, 0], np.mean(single, axis=0).reshape(-1), rtol=1e-12)
    np.testing.assert_allclose(out[:, 1], np.asarray(mod._run(member(0), u[:, 1])).reshape(-1))


def test_stratified_aprbs_puts_one_level_in_each_bin():
    import jax

    mod = _load()
    u = np.asarray(mod.stratified_aprbs(jax.random.key(3), 300))
    assert u.shape == (300, 2)
    for ch in range(2):
        starts = np.r_[True, np.diff(u[:, ch]) != 0]
        levels = u[starts, ch]
        bins = np.floor((levels + mod.AMPLITUDE) / (2 * mod.AMPLITUDE) * len(levels)).astype(int)
        assert sorted(bins) == list(range(len(levels)))  # exactly one level per bin
        # the hold times are the library APRBS's for the same key
        plain = np.asarray(mod._signal("aprbs", jax.random.key(3), 300))[:, ch]
        np.testing.assert_array_equal(starts, np.r_[True, np.diff(plain) != 0])
    # swing: the same levels' bins, alternating between the lower and the upper half
    w = np.asarray(mod.stratified_aprbs(jax.random.key(3), 300, swing=True))
    for ch in range(2):
        levels = w[np.r_[True, np.diff(w[:, ch]) != 0], ch]
        bins = np.floor((levels + mod.AMPLITUDE) / (2 * mod.AMPLITUDE) * len(levels)).astype(int)
        assert sorted(bins) == list(range(len(levels)))
        upper = bins >= len(levels) // 2
        assert np.all(upper[1:] != upper[:-1])
    # slowswing (hold_scale 2): the same alternation, on the APRBS hold times of twice the range
    s = np.asarray(mod.design_signal((("slowswing", 1.0),), jax.random.key(5), 300))
    slow = mod._make_signal(
        "aprbs",
        jax.random.split(jax.random.key(5), 1)[0],
        300,
        dt=mod.DT,
        amplitude=mod.AMPLITUDE,
        hold_min=2 * mod.HOLD_MIN,
        hold_max=2 * mod.HOLD_MAX,
    )
    for ch in range(2):
        starts = np.r_[True, np.diff(s[:, ch]) != 0]
        np.testing.assert_array_equal(starts, np.r_[True, np.diff(np.asarray(slow)[:, ch]) != 0])
        levels = s[starts, ch]
        bins = np.floor((levels + mod.AMPLITUDE) / (2 * mod.AMPLITUDE) * len(levels)).astype(int)
        upper = bins >= len(levels) // 2
        assert np.all(upper[1:] != upper[:-1])
        # fewer, longer holds than the swing class's: at least 2 * HOLD_MIN samples each
        assert np.all(np.diff(np.flatnonzero(starts)) >= 2 * mod.HOLD_MIN)


def test_level_draws_are_jax_randoms_permutation_and_uniform():
    import jax

    mod = _load()
    for count in (1, 37):
        k_perm, k_off = jax.random.split(jax.random.key(count))
        bins, offset = mod.level_draws(k_perm, k_off, count, np.float64)
        np.testing.assert_array_equal(bins, np.asarray(jax.random.permutation(k_perm, count)))
        uniform = jax.random.uniform(k_off, (count,), dtype=np.float64)
        np.testing.assert_array_equal(offset, np.asarray(uniform))


def test_slow_joint1_swing_is_slowswing_on_joint_1_and_swing_on_joint_2():
    import jax

    mod = _load()
    key = jax.random.key(7)
    both = np.asarray(mod.design_signal((("slowswing1", 1.0),), key, 300))
    slow = np.asarray(mod.design_signal((("slowswing", 1.0),), key, 300))
    fast = np.asarray(mod.design_signal((("swing", 1.0),), key, 300))
    assert both.shape == (300, 2) and np.all(np.abs(both) <= mod.AMPLITUDE)
    np.testing.assert_array_equal(both[:, 0], slow[:, 0])
    np.testing.assert_array_equal(both[:, 1], fast[:, 1])
    # the two channels really differ in their hold times (joint 1 holds at least 2 * HOLD_MIN)
    starts = [np.flatnonzero(np.r_[True, np.diff(both[:, ch]) != 0]) for ch in range(2)]
    assert np.all(np.diff(starts[0]) >= 2 * mod.HOLD_MIN) and len(starts[0]) < len(starts[1])
    assert mod.parse_design("saprbs:2+slowswing1:1+chirp:1")[1] == ("slowswing1", 0.25)


def test_worst_gap_ranks_by_the_record_a_member_does_worst_on():
    import jax

    mod = _load()
    members = jaxdrn.init_ensemble(jax.random.split(jax.random.key(1), 3), 2, n_in=1, n_out=1)
    u = np.asarray(jax.random.uniform(jax.random.key(2), (40, 2), minval=-1.0, maxval=1.0))
    runs = np.asarray(mod._run_members(members, u[:, 0])).reshape(3, -1)
    wiggle = 0.05 * np.sin(np.arange(40.0))
    # record A follows member 0 and its reference is exact; record B follows member 1 and its
    # reference is off by a wiggle: each member's worst gap may come from either record
    recs = []
    for y, ref in ((runs[0] + wiggle, runs[0] + wiggle), (runs[1] + wiggle, runs[1] - wiggle)):
        recs.append({"u": u, "y": np.stack([y, y], 1), "reference": np.stack([ref, ref], 1)})
    fit = lambda y, c: float(np.asarray(jaxdrn.metrics(y, c)["fit"]).ravel()[0])
    expected = [
        max(fit(r["y"][:, 0], r["reference"][:, 0]) - fit(r["y"][:, 0], runs[i]) for r in recs)
        for i in range(3)
    ]
    cfg = mod.dataclasses.replace(mod.BEST, rank="worst-gap")
    np.testing.assert_allclose(mod.rank_members(cfg, members, recs, 0), expected, rtol=1e-9)
    # "mean-gap": the mean over the records instead of the worst
    mean = [np.mean([fit(r["y"][:, 0], r["reference"][:, 0]) - fit(r["y"][:, 0], runs[i])
                     for r in recs]) for i in range(3)]  # fmt: skip
    mean_cfg = mod.dataclasses.replace(cfg, rank="mean-gap")
    np.testing.assert_allclose(mod.rank_members(mean_cfg, members, recs, 0), mean, rtol=1e-9)
    # "stopping": the free-run mean squared error on the first record only
    stopping = mod.rank_members(mod.dataclasses.replace(cfg, rank="stopping"), members, recs, 0)
    np.testing.assert_allclose(stopping, np.mean((runs - recs[0]["y"][:, 0]) ** 2, axis=1))


def test_member_gaps_contain_the_chosen_model(quick):
    _, results = quick
    records = {"aprbs": "validation", "steps": "steps", "multisine": "multisine", "chirp": "chirp"}
    for net in ("drn1", "drn2"):
        for cls, rec in records.items():
            e = results["robustness"][net][cls]
            for i, seed in enumerate(results["ensembles"]):
                info = seed["ensemble_default"][net]
                gaps = info["member_gaps"][rec]
                assert len(gaps) == info["members"]
                # the chosen model is the committee of the members ranked first
                chosen = e["fit"][i] - e["reference"][i]
                assert info["committee_gaps"][rec] == pytest.approx(chosen, abs=1e-9)
                order = np.argsort(info["rank_values"], kind="stable")
                assert info["committee"] == order[: len(info["committee"])].tolist()
                assert info["best"] == info["committee"][0]
                if len(info["committee"]) == 1:
                    assert gaps[info["best"]] == pytest.approx(chosen, abs=1e-9)
            check = results["selection_check"][net][cls]
            if all(len(s["ensemble_default"][net]["committee"]) == 1 for s in results["ensembles"]):
                # no single member can pass the best member (a committee can)
                assert check["best_member"] >= e["mean_minus_reference"] - 1e-9
            assert check["best_member_worst_seed"] <= check["best_member"]
