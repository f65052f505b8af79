"""Identify a system from measured logs: CSV in, chosen DRN, metrics, residual tests and plots out.

Without real logs at hand, this script first writes synthetic ones: the simulated two-link robot
(P servo with kd = 0, APRBS commands, the default M_u) with sensor noise on the angles, each
record cut so that it starts in mid-motion (not at rest). Then it runs what a user with their own
files runs:

    python examples/identify_measured.py --out out/identify
    # the same from the shell, on your own files:
    jaxdrn identify train.csv --input p1,p2 --output theta1,theta2 --validation test.csv --out out

`--quick` uses a short record and a one-candidate grid (what the tests run).
"""

import argparse
import math
import pathlib

import matplotlib

matplotlib.use("Agg")
import jax
import numpy as np

import jaxdrn


def write_synthetic_logs(folder, *, n_train=2000, n_test=1000, noise=0.005, skip=40, seed=0):
    """Write train.csv and test.csv from the simulated robot, with noise, starting in motion.

    **Arguments:**

    - `folder`: where to write.
    - `n_train`, `n_test`: samples per file.
    - `noise`: standard deviation of the angle sensor noise [rad].
    - `skip`: samples dropped at the start of each record, so it does not start at rest.
    - `seed`: seed of the commands and the noise.

    **Returns:** the paths (train, test).
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    data = jaxdrn.make_dataset(n_train=n_train + skip, n_val=n_test + skip, key=seed)
    rng = np.random.default_rng(seed)
    paths = []
    for name, u, y in (("train", data.u_train, data.y_train), ("test", data.u_val, data.y_val)):
        u, y = np.asarray(u)[skip:], np.asarray(y)[skip:]
        y = y + noise * rng.normal(size=y.shape)
        record = jaxdrn.IOData(
            u, y, data.dt, input_names=["p1", "p2"], output_names=["theta1", "theta2"]
        )
        path = folder / f"{name}.csv"
        jaxdrn.write_csv(path, record)
        paths.append(path)
    return tuple(paths)


def main(argv=None):
    """Write synthetic logs, identify, test the residuals, save the model and the plots.

    **Arguments:**

    - `argv`: command-line arguments (default `sys.argv[1:]`).

    **Returns:** the `jaxdrn.Identification`.
    """
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/identify", help="output folder")
    p.add_argument("--quick", action="store_true", help="short records, one small candidate")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # an application's choice: LM is safer in float64
    out = pathlib.Path(args.out)
    n_train, n_test = (400, 200) if args.quick else (2000, 1000)
    train_csv, test_csv = write_synthetic_logs(out, n_train=n_train, n_test=n_test)

    # 1. Records from CSV (the sample time from the time column "t").
    train = jaxdrn.read_csv(train_csv, input="p1,p2", output="theta1,theta2", time="t")
    test = jaxdrn.read_csv(test_csv, input="p1,p2", output="theta1,theta2", time="t")
    print(train, test, sep="\n")

    # 2. Identification: normalisation, hold-out, candidates, ensembles, selection.
    # quick: one small candidate of one member, 5 search epochs, then trained on to 10 (every
    # stage of the default run; training on reuses the search's compiled program)
    quick = dict(
        hidden=(3,), orders=((2, 2),), ensemble=1, epochs=10, search_epochs=5, warm_start_epochs=5
    )
    options = quick if args.quick else {}
    result = jaxdrn.identify(train, validation=test, progress=True, **options)
    print(result.table())
    model = result.model
    jaxdrn.save_model(out / "model.jaxdrn", model)

    # 3. Scores on the test record: one-step-ahead and free run, from its initial window.
    for k in (1, 10, math.inf):
        m = jaxdrn.prediction_metrics(model, test, k)
        print(f"test k={k}: FIT " + ", ".join(f"{f:.1f}%" for f in m["fit"]))

    # 4. Residual tests and plots.
    resid = jaxdrn.residual_analysis(model, test)
    print(resid.verdict())
    jaxdrn.plot_residuals(resid, out / "residuals.png")
    jaxdrn.compare(model, test, path=out / "compare.png")
    return result


if __name__ == "__main__":
    main()
