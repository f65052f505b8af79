"""A seeds x payloads sweep that runs unchanged on a laptop, a multi-GPU box or a cluster.

Simulates the identification experiment for several payloads (`make_dataset(payloads=...)`),
trains every initialisation on every payload variant (`fit_ensemble(..., variants=True)`) with
the members sharded over a mesh of all `jax.devices()`, and prints and writes a per-payload
summary (best validation FIT% of joint 1 over the seeds).

Where it runs decides only how many devices `jax.devices()` holds:

    python examples/run_sweep.py --quick                      # laptop: 1 CPU device
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
        python examples/run_sweep.py --quick                  # 4 CPU devices in one process
    # several processes (hosts, or one machine): the same command in each, with
    JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\
        python examples/run_sweep.py                          # (process_id 1 on the other)

Under Slurm or Open MPI (`srun`, `mpirun`) `jax.distributed.initialize()` finds all of that by
itself. Only process 0 prints and writes.
"""

import argparse
import json
import os
import pathlib


def init_distributed():
    """Join a multi-process run when the environment describes one; else do nothing.

    **Returns:** True when `jax.distributed.initialize` was called.
    """
    import jax

    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
        return True
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1 or "OMPI_COMM_WORLD_SIZE" in os.environ:
        jax.distributed.initialize()  # cluster auto-detection
        return True
    return False


def main(argv=None):
    """Run the sweep.

    **Arguments:**
    - `argv`: command-line arguments (default: `sys.argv[1:]`).

    **Returns:** the summary dict (one entry per payload).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sweep (a minute on a CPU)")
    parser.add_argument("--seeds", type=int, default=None, help="initialisations per payload")
    # Adam by default: LM on several forced CPU devices hung here (see README, Running bigger)
    parser.add_argument("--method", default="adam", choices=("adam", "lm", "gd"))
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--out", default="out/sweep.json", help="summary JSON path")
    args = parser.parse_args(argv)

    distributed = init_distributed()  # before any other JAX call
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)  # the application's choice; jaxdrn never sets it
    import optax

    import jaxdrn

    optimisers = {
        "adam": lambda: optax.adam(1e-2),
        "gd": lambda: optax.sgd(1e-2),
        "lm": jaxdrn.LevenbergMarquardt,
    }
    mesh = jax.make_mesh((len(jax.devices()),), ("members",))
    seeds = args.seeds or (4 if args.quick else 64)
    payloads = [0.0, 0.5, 1.0, 2.0] if args.quick else list(np.linspace(0.0, 2.0, 9))
    n = 200 if args.quick else 1000
    data = jaxdrn.make_dataset(n_train=n, n_val=n, payloads=payloads, mesh=mesh)
    # joint 1 (column 0); one list entry per payload variant
    col = lambda a: [np.asarray(a[p, :, 0]) for p in range(len(payloads))]
    u, y, uv, yv = col(data.u_train), col(data.y_train), col(data.u_val), col(data.y_val)
    models = jaxdrn.init_ensemble(
        jax.random.split(jax.random.key(0), seeds), 10, input_scaling=(0.0, 10.0)
    )
    res = jaxdrn.fit_ensemble(
        models, u, y, variants=True, validation=list(zip(uv, yv, strict=True)),
        optimiser=optimisers[args.method](), mesh=mesh,
        stopping=jaxdrn.Stopping(epochs=args.epochs or (20 if args.quick else 300)),
    )  # fmt: skip
    summary = {}
    for p, mass in enumerate(payloads):
        members = np.flatnonzero(res.variant == p)
        i = int(members[np.argmin(res.best_val[members])])
        model = jax.tree_util.tree_map(lambda a, i=i: a[i], res.models)
        fit = float(np.ravel(jaxdrn.evaluate(model, uv[p], yv[p])["fit"])[0])
        summary[f"{float(mass):.2f} kg"] = {"best_seed": int(res.init[i]), "val_fit_pct": fit}
    if jax.process_index() == 0:
        print(f"{jax.process_count()} process(es), {len(jax.devices())} device(s) "
              f"({jax.default_backend()}), distributed: {distributed}; {seeds} seeds x "
              f"{len(payloads)} payloads")  # fmt: skip
        for mass, s in summary.items():
            fit, seed = s["val_fit_pct"], s["best_seed"]
            print(f"  payload {mass}: best validation FIT {fit:.1f}% (seed {seed})")
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


if __name__ == "__main__":
    main()
