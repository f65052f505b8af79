"""Simulate the default robot under the default identification experiment and plot it.

Runs `jaxdrn.make_dataset()` (PD joint servo, APRBS commands, the default M_u: time-varying payload,
Coulomb friction, disturbance torque) and saves `robot_experiment.png` to `--out` (default `out/`):
commands, joint angles and armature voltages of the training block and the validation record.

    python examples/simulate_robot.py --out out/
"""

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import jaxdrn


def main(argv=None):
    """Run the default experiment and save the plot.

    **Arguments:**

    - `argv`: command-line arguments (default: `sys.argv[1:]`).

    **Returns:**

    The path of the saved PNG.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out", help="output directory (default: out/)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the excitation signals")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    data = jaxdrn.make_dataset(key=args.seed)
    t_train = np.arange(data.u_train.shape[0]) * data.dt
    t_val = t_train[-1] + data.dt + np.arange(data.u_val.shape[0]) * data.dt
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for j in range(2):
        for t, u, y, v, label in (
            (t_train, data.u_train, data.y_train, data.v_train, "training"),
            (t_val, data.u_val, data.y_val, data.v_val, "validation"),
        ):
            axes[0, j].plot(t, np.asarray(u[:, j]), lw=0.8, label=label)
            axes[1, j].plot(t, np.asarray(y[:, j]), lw=0.8, label=label)
            axes[2, j].plot(t, np.asarray(v[:, j]), lw=0.8, label=label)
        axes[0, j].set_title(f"joint {j + 1}")
        axes[0, j].set_ylabel("command p [V]")
        axes[1, j].set_ylabel("theta [rad]")
        axes[1, j].axhline(1.57, color="k", lw=0.5, ls="--")
        axes[1, j].axhline(-1.57, color="k", lw=0.5, ls="--")
        axes[2, j].set_ylabel("armature voltage [V]")
        axes[2, j].set_xlabel("t [s]")
        axes[0, j].legend(loc="upper right", fontsize=8)
    r = data.report
    fig.suptitle(
        f"default robot, P servo (kd = 0), dt = {data.dt} s: "
        f"max |theta| = {r.max_abs_theta:.2f} rad, "
        f"voltage saturated {100 * r.saturated_fraction:.0f}% of samples, "
        f"clipped {r.clipped_train + r.clipped_val}"
    )
    fig.tight_layout()
    path = out / "robot_experiment.png"
    fig.savefig(path, dpi=120)
    print(f"saved {path}")
    return path


if __name__ == "__main__":
    main()
