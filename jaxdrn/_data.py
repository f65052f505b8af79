"""Measured input/output records: `IOData`, `read_csv`, `.npz` files, DataFrames and benchmarks.

A record is host data (NumPy float64): inputs (Q, n_in), outputs (Q, n_out), a sample time and
channel names. A list of records is several experiments (each starts from its own initial
conditions). Everything is checked where it enters, so that a bad cell is reported with its row and
column rather than surfacing later as a NaN loss.
"""

from __future__ import annotations

import csv
import io
import math
import os

import numpy as np

# Time stamps may jitter by this fraction of the sample time (rounding in a logger's text output)
# before a record counts as non-uniformly sampled.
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


# --------------------------------------------------------------------------------------------------
# CSV files and DataFrames


def _columns(spec, header: list[str] | None, n_cols: int, what: str) -> list[int]:
    """Column indices from names or indices ("a,b", ["a", 1], 0)."""
    if isinstance(spec, str):
        spec = [s.strip() for s in spec.split(",") if s.strip()]
    elif isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        spec = [spec]
    spec = list(spec)
    if not spec:
        raise ValueError(f"`{what}` names no column.")
    out = []
    for c in spec:
        if isinstance(c, (int, np.integer)) and not isinstance(c, bool):
            if not -n_cols <= int(c) < n_cols:
                raise ValueError(f"`{what}`: column index {c} is out of range ({n_cols} columns).")
            out.append(int(c) % n_cols)
        elif isinstance(c, str):
            if header is not None and c in header:
                out.append(header.index(c))
            elif c.lstrip("-").isdigit():
                out.append(_columns([int(c)], header, n_cols, what)[0])
            else:
                have = ", ".join(repr(h) for h in header) if header else "none (no header row)"
                raise ValueError(f"`{what}`: no column {c!r}; the columns are {have}.")
        else:
            raise TypeError(f"`{what}` must be column names or indices; got {c!r}.")
    return out


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _table_from_rows(rows: list[list[str]], source: str):
    """(header or None, float matrix, first data line number) from the rows of a CSV file."""
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{source}: the file holds no data.")
    header = None
    if not all(_is_number(c) for c in rows[0]):
        header = [c.strip() for c in rows[0]]
        rows = rows[1:]
    n = len(header) if header is not None else len(rows[0])
    first_line = 2 if header is not None else 1
    table = np.empty((len(rows), n))
    for i, row in enumerate(rows):
        if len(row) != n:
            raise ValueError(
                f"{source}: row {i + first_line} has {len(row)} cells but the file has {n} columns."
            )
        for j, cell in enumerate(row):
            try:
                table[i, j] = float(cell)
            except ValueError:
                col = repr(header[j]) if header is not None else j
                raise ValueError(
                    f"{source}: row {i + first_line}, column {col}: {cell.strip()!r} is not a "
                    "number."
                ) from None
    return header, table, first_line


def _check_table(table, header, cols, first_line, source):
    for j in cols:
        bad = np.flatnonzero(~np.isfinite(table[:, j]))
        if bad.size:
            col = repr(header[j]) if header is not None else j
            raise ValueError(
                f"{source}: column {col} is {table[bad[0], j]} at row {bad[0] + first_line} "
                f"({bad.size} such rows); remove or interpolate those samples."
            )


def sample_time(t, *, source: str = "time") -> float:
    """The sample time of uniformly spaced, increasing time stamps.

    **Arguments:**

    - `t`: time stamps, shape (Q,).
    - `source`: name for messages.

    **Returns:** the median spacing; raises ValueError for non-uniform or non-increasing stamps.
    """
    t = np.asarray(t, np.float64)
    if t.size < 2:
        raise ValueError(f"{source}: need at least 2 time stamps to find the sample time.")
    d = np.diff(t)
    dt = float(np.median(d))
    if not dt > 0:
        raise ValueError(f"{source}: the time stamps do not increase.")
    off = np.flatnonzero(np.abs(d - dt) > TIME_JITTER * dt)
    if off.size:
        i = int(off[0])
        raise ValueError(
            f"{source}: the time stamps are not uniform: step {d[i]:g} between samples {i} and "
            f"{i + 1} (t = {t[i]:g} -> {t[i + 1]:g}) but the median step is {dt:g} "
            f"({off.size} irregular steps); resample the record to a constant sample time."
        )
    return dt


def read_csv(path, *, input, output, dt: float | None = None, time=None) -> IOData:
    """Read a record from a CSV file (or a pandas DataFrame).

    A first row with any non-numeric cell is the header. Columns are chosen by header name or by
    zero-based index; a comma-separated string names several ("tau1,tau2").

    **Arguments:**

    - `path`: a CSV file path, a text file object, or a pandas DataFrame.
    - `input`: the input column(s).
    - `output`: the output column(s).
    - `dt`: the sample time in seconds; or
    - `time`: the time column, from which `dt` is found (uniform sampling is checked).

    **Returns:** an `IOData` with the column names as channel names.
    """
    if hasattr(path, "columns") and hasattr(path, "to_numpy"):  # a pandas DataFrame
        source = "DataFrame"
        header = [str(c) for c in path.columns]
        try:
            table = path.to_numpy(dtype=np.float64)
        except (TypeError, ValueError):
            for c in path.columns:
                try:
                    path[c].to_numpy(dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"DataFrame column {str(c)!r} holds non-numeric cells."
                    ) from None
            raise
        first_line, name = 0, ""
    else:
        if hasattr(path, "read"):
            text, source, name = path.read(), "CSV data", ""
        else:
            source = os.fspath(path)
            if not os.path.exists(source):
                raise FileNotFoundError(f"`path`: no such file {source!r}.")
            with open(source, newline="") as f:
                text = f.read()
            name = os.path.basename(source)
        try:
            dialect = csv.Sniffer().sniff(text[:4096], delimiters=",;\t ")
        except csv.Error:
            dialect = csv.excel
        rows = list(csv.reader(io.StringIO(text), dialect))
        if dialect.delimiter == " ":  # several spaces in a row make empty cells
            rows = [[c for c in r if c != ""] for r in rows]
        header, table, first_line = _table_from_rows(rows, source)
    n_cols = table.shape[1]
    ins = _columns(input, header, n_cols, "input")
    outs = _columns(output, header, n_cols, "output")
    _check_table(table, header, ins + outs, first_line, source)
    if dt is None and time is None:
        raise ValueError("give `dt` (the sample time in seconds) or `time` (the time column).")
    if time is not None:
        (tc,) = _columns(time, header, n_cols, "time")
        _check_table(table, header, [tc], first_line, source)
        found = sample_time(table[:, tc], source=f"{source} column {time!r}")
        if dt is not None and not math.isclose(float(dt), found, rel_tol=TIME_JITTER):
            raise ValueError(f"`dt`={dt} disagrees with the time column's sample time {found:g}.")
        dt = found if dt is None else dt
    if table.shape[0] < 2:
        raise ValueError(f"{source}: need at least 2 samples; got {table.shape[0]}.")
    label = (lambda j: header[j]) if header is not None else (lambda j: f"col{j}")
    return IOData(
        table[:, ins], table[:, outs], dt,
        input_names=[label(j) for j in ins], output_names=[label(j) for j in outs], name=name,
    )  # fmt: skip


def write_csv(path, data: IOData, *, time: bool = True) -> None:
    """Write a record as a CSV file with a header row (and a time column "t" by default).

    **Arguments:**

    - `path`: the file.
    - `data`: the record.
    - `time`: whether to write the time column.
    """
    cols = list(data.input_names) + list(data.output_names)
    table = np.concatenate([data.u, data.y], axis=1)
    if time:
        cols = ["t"] + cols
        table = np.concatenate([np.arange(data.n_samples)[:, None] * data.dt, table], axis=1)
    np.savetxt(path, table, delimiter=",", header=",".join(cols), comments="", fmt="%.10g")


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
