"""Measured input/output records: `IOData`, `.npz` files, several experiments, benchmarks.

A record is host data (NumPy float64): inputs (Q, n_in), outputs (Q, n_out), a sample time and
channel names. A list of records is several experiments (each starts from its own initial
conditions). Everything is checked where it enters, so that a bad cell is reported with its row and
column rather than surfacing later as a NaN loss.
"""

from __future__ import annotations

import math
import os

import numpy as np

# Records whose sample times differ by more than this fraction are not one experiment set (also
# the jitter of time stamps `read_csv` accepts: rounding in a logger's text output).
TIME_JITTER = 0.01


def _as_matrix(name: str, x) -> np.ndarray:
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be an array of numbers; got {type(x).__name__}.") from None
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise TypeError(f"`{name}` must be an array of numbers; got dtype {arr.dtype}.")
    arr = np.asarray(arr, np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] == 0:
        raise ValueError(f"`{name}` must have shape (Q,) or (Q, n); got shape {arr.shape}.")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        kind = "NaN" if np.isnan(arr[row, col]) else "infinite"
        raise ValueError(
            f"`{name}` is {kind} at row {row}, column {col} ({int(bad.sum())} non-finite values "
            "in all); remove or interpolate those samples."
        )
    return arr


def _names(name: str, names, n: int, default: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{default}{i}" for i in range(n))
    if isinstance(names, str):
        names = (names,)
    names = tuple(str(s) for s in names)
    if len(names) != n:
        raise ValueError(f"`{name}` has {len(names)} names but the data has {n} columns.")
    return names


class IOData:
    """One measured experiment: inputs, outputs and sample time (NumPy float64, host side).

    **Attributes:**

    - `u`: inputs, shape (Q, n_in).
    - `y`: outputs, shape (Q, n_out).
    - `dt`: sample time in seconds.
    - `input_names`, `output_names`: channel names (tuples of str).
    - `name`: a label for reports (e.g. the file name).
    """

    def __init__(self, u, y, dt, *, input_names=None, output_names=None, name: str = ""):
        """Check and store a record.

        **Arguments:**

        - `u`: inputs, (Q,) or (Q, n_in).
        - `y`: outputs, (Q,) or (Q, n_out).
        - `dt`: sample time in seconds (> 0).
        - `input_names`, `output_names`: optional channel names (default "u0", ..., "y0", ...).
        - `name`: optional label.
        """
        self.u = _as_matrix("u", u)
        self.y = _as_matrix("y", y)
        if self.u.shape[0] != self.y.shape[0]:
            raise ValueError(
                f"`u` has {self.u.shape[0]} samples but `y` has {self.y.shape[0]}; "
                "they must have the same length."
            )
        if self.u.shape[0] < 2:
            raise ValueError(f"a record needs at least 2 samples; got {self.u.shape[0]}.")
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)):
            raise TypeError(f"`dt` must be a positive number (seconds); got {dt!r}.")
        if not (math.isfinite(float(dt)) and float(dt) > 0):
            raise ValueError(f"`dt` must be a positive number (seconds); got {dt!r}.")
        self.dt = float(dt)
        self.input_names = _names("input_names", input_names, self.u.shape[1], "u")
        self.output_names = _names("output_names", output_names, self.y.shape[1], "y")
        self.name = str(name)

    @property
    def n_samples(self) -> int:
        """Number of samples Q."""
        return self.u.shape[0]

    @property
    def n_in(self) -> int:
        """Number of input channels."""
        return self.u.shape[1]

    @property
    def n_out(self) -> int:
        """Number of output channels."""
        return self.y.shape[1]

    def __len__(self) -> int:
        return self.n_samples

    def __repr__(self) -> str:
        label = f" {self.name!r}" if self.name else ""
        return (
            f"IOData{label}(Q={self.n_samples}, inputs={list(self.input_names)}, "
            f"outputs={list(self.output_names)}, dt={self.dt:g})"
        )

    def _like(self, u, y, name=None) -> IOData:
        return IOData(
            u, y, self.dt, input_names=self.input_names, output_names=self.output_names,
            name=self.name if name is None else name,
        )  # fmt: skip

    def segment(self, start: int, stop: int | None = None) -> IOData:
        """Samples `start` to `stop` (exclusive) as a new record.

        **Arguments:**

        - `start`, `stop`: sample indices as in Python slicing (no step).

        **Returns:** an `IOData`.
        """
        return self._like(self.u[start:stop], self.y[start:stop])

    def split(self, fraction: float) -> tuple[IOData, IOData]:
        """Split in time: the first `fraction` of the samples, and the rest (disjoint).

        **Arguments:**

        - `fraction`: share of the samples in the first part, in (0, 1).

        **Returns:** a pair `(first, second)` of `IOData`.
        """
        if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.floating)):
            raise TypeError(f"`fraction` must be a number in (0, 1); got {fraction!r}.")
        if not 0.0 < float(fraction) < 1.0:
            raise ValueError(f"`fraction` must be in (0, 1); got {fraction!r}.")
        cut = int(round(float(fraction) * self.n_samples))
        if cut < 2 or self.n_samples - cut < 2:
            raise ValueError(
                f"`fraction`={fraction} leaves fewer than 2 samples in one part of a "
                f"{self.n_samples}-sample record."
            )
        return (
            self._like(self.u[:cut], self.y[:cut], name=f"{self.name}[:{cut}]"),
            self._like(self.u[cut:], self.y[cut:], name=f"{self.name}[{cut}:]"),
        )

    @classmethod
    def from_npz(cls, path, *, u: str = "u", y: str = "y", dt: float | None = None) -> IOData:
        """Load a record from a NumPy `.npz` file.

        **Arguments:**

        - `path`: the file.
        - `u`, `y`: names of the input and output arrays in the file.
        - `dt`: sample time; default the file's scalar `dt` array.

        **Returns:** an `IOData` (channel names from `input_names`/`output_names` arrays if there).
        """
        if not os.path.exists(os.fspath(path)):
            raise FileNotFoundError(f"`path`: no such file {os.fspath(path)!r}.")
        with np.load(path, allow_pickle=False) as f:
            for key in (u, y):
                if key not in f.files:
                    raise ValueError(f"{path!r} has no array {key!r}; it holds {sorted(f.files)}.")
            if dt is None:
                if "dt" not in f.files:
                    raise ValueError(f"{path!r} has no `dt` array; pass `dt=`.")
                dt = float(f["dt"])
            names = {k: f[k].tolist() for k in ("input_names", "output_names") if k in f.files}
            return cls(f[u], f[y], dt, name=os.path.basename(os.fspath(path)), **names)

    def to_npz(self, path) -> None:
        """Write the record to a `.npz` file that `IOData.from_npz` reads back.

        **Arguments:**

        - `path`: the file.
        """
        np.savez(
            path, u=self.u, y=self.y, dt=np.asarray(self.dt),
            input_names=np.asarray(self.input_names), output_names=np.asarray(self.output_names),
        )  # fmt: skip


def as_records(data, name: str = "data") -> list[IOData]:
    """One record or a list of them as a non-empty list of records with the same channels.

    **Arguments:**

    - `data`: an `IOData` or a list/tuple of them.
    - `name`: the argument's name for messages.

    **Returns:** a list of `IOData`.
    """
    items = list(data) if isinstance(data, (list, tuple)) else [data]
    if not items:
        raise ValueError(f"`{name}` is an empty list; give at least one record.")
    for i, r in enumerate(items):
        if not isinstance(r, IOData):
            raise TypeError(
                f"`{name}` must be a jaxdrn.IOData or a list of them; item {i} is "
                f"{type(r).__name__} (wrap arrays with jaxdrn.IOData(u, y, dt))."
            )
    first = items[0]
    for i, r in enumerate(items[1:], 1):
        if (r.n_in, r.n_out) != (first.n_in, first.n_out):
            raise ValueError(
                f"`{name}`[{i}] has {r.n_in} inputs and {r.n_out} outputs but `{name}`[0] has "
                f"{first.n_in} and {first.n_out}."
            )
        if not math.isclose(r.dt, first.dt, rel_tol=TIME_JITTER):
            raise ValueError(f"`{name}`[{i}] has dt={r.dt:g} but `{name}`[0] has dt={first.dt:g}.")
    return items


def from_benchmark(record, *, name: str | None = None) -> IOData:
    """Convert a record of the `nonlinear-benchmarks` package (`Input_output_data`) to `IOData`.

    **Arguments:**

    - `record`: an object with `u`, `y` and `sampling_time` attributes.
    - `name`: label (default the record's own name).

    **Returns:** an `IOData` (sample time 1 when the benchmark is in discrete time).
    """
    for attr in ("u", "y"):
        if not hasattr(record, attr):
            raise TypeError(f"`record` has no `{attr}`; expected a nonlinear_benchmarks record.")
    dt = getattr(record, "sampling_time", None)
    dt = 1.0 if dt is None else float(dt)
    return IOData(record.u, record.y, dt, name=name or str(getattr(record, "name", "")))


def load_benchmark(name: str, **kwargs):
    """Load a public benchmark through the optional `nonlinear-benchmarks` package.

    Downloads on first use (needs internet access); install with `pip install jaxdrn[datasets]`.

    **Arguments:**

    - `name`: a loader of that package, e.g. "Silverbox", "Cascaded_Tanks", "EMPS", "CED",
      "WienerHammerBenchMark".
    - `kwargs`: passed to the loader.

    **Returns:** `(train, test)`, each an `IOData` or a list of them, as the package splits them.
    """
    try:
        import nonlinear_benchmarks as nlb
    except ImportError:
        raise ImportError(
            "load_benchmark needs the `nonlinear-benchmarks` package: "
            "pip install 'jaxdrn[datasets]'."
        ) from None
    loader = getattr(nlb, name, None)
    if not callable(loader):
        raise ValueError(f"`name`: nonlinear_benchmarks has no loader {name!r}.")
    parts = loader(**kwargs)
    conv = lambda p: (
        [from_benchmark(r) for r in p] if isinstance(p, (list, tuple)) else (from_benchmark(p))
    )
    if isinstance(parts, tuple) and len(parts) == 2 and not hasattr(parts, "u"):
        return conv(parts[0]), conv(parts[1])
    return conv(parts)
