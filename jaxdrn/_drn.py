"""The Digital Recurrent Network of the paper's Fig. 1, eqs. (9)-(11), generalised.

Generalised to delay sets and MIMO. Layout of the weights (the paper's case is
`input_delays=(0, 1)`, `feedback_delays=(1, 2)`, one input and one output): column `k * n_in + i`
of `w1` multiplies input `i` delayed by `input_delays[k]`; column `k * n_out + o` of `w3`
multiplies output `o` delayed by `feedback_delays[k]`. So for the paper `w1[j] = (omega1_1j,
omega1_2j)` multiplies `[p(t), p(t-1)]` and `w3[j] = (omega3_1j, omega3_2j)` multiplies
`[c(t-1), c(t-2)]`. With one output `w2` is (m,) and `b2` a scalar; with several, (n_out, m) and
(n_out,).
"""

import copy
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._convert import as_array
from ._validate import check_choice, check_finite, check_positive_int, is_concrete

Scaling = tuple[tuple[float, ...], tuple[float, ...]]


def _as_delays(name: str, delays, minimum: int) -> tuple[int, ...]:
    try:
        items = tuple(delays)
    except TypeError:
        raise TypeError(f"`{name}` must be a sequence of integers; got {delays!r}.") from None
    # int(0.5) or int("1") would silently make a different network
    if any(isinstance(d, bool) or not isinstance(d, (int, np.integer)) for d in items):
        raise TypeError(f"`{name}` must be a sequence of integers; got {delays!r}.")
    out = tuple(int(d) for d in items)
    if not out or any(d < minimum for d in out) or len(set(out)) != len(out):
        raise ValueError(
            f"`{name}` must be a non-empty set of distinct integers >= {minimum}; got {delays!r}."
        )
    return tuple(sorted(out))


def _channel_pair(name: str, pair, n: int, parts: str):
    """Two length-n float64 arrays from a pair of scalars or length-n sequences."""
    try:
        first, second = (np.broadcast_to(np.asarray(p, dtype=np.float64), (n,)) for p in pair)
    except (TypeError, ValueError):
        raise ValueError(
            f"`{name}` must be a pair ({parts}) of scalars or length-{n} sequences; got {pair!r}."
        ) from None
    return first, second


def _as_scaling(name: str, scaling, n: int) -> Scaling | None:
    if scaling is None:
        return None
    offset, scale = _channel_pair(name, scaling, n, "offset, scale")
    check_finite(f"{name}[0]", offset)
    if np.any(scale <= 0) or not np.all(np.isfinite(scale)):
        raise ValueError(f"`{name}[1]` (the scale) must be finite and positive; got {scale}.")
    return tuple(float(v) for v in offset), tuple(float(v) for v in scale)


def _as_bounds(name: str, bounds, n: int) -> Scaling | None:
    if bounds is None:
        return None
    low, high = _channel_pair(name, bounds, n, "lower, upper")
    check_finite(f"{name}[0]", low)
    check_finite(f"{name}[1]", high)
    if np.any(low >= high):
        raise ValueError(
            f"`{name}`: every lower bound must be below its upper bound; got {bounds!r}."
        )
    return tuple(float(v) for v in low), tuple(float(v) for v in high)


class DRN(eqx.Module):
    """A Digital Recurrent Network: tanh hidden layer fed by delayed inputs and fed-back outputs.

    `__call__` handles one (unbatched) sequence; `vmap` for batches of networks or sequences.
    """

    w1: Float[Array, "m di"]
    w3: Float[Array, "m df"]
    b1: Float[Array, " m"]
    w2: Float[Array, "*o m"]
    b2: Float[Array, "*o"]
    hidden: int = eqx.field(static=True)
    n_in: int = eqx.field(static=True)
    n_out: int = eqx.field(static=True)
    input_delays: tuple[int, ...] = eqx.field(static=True)
    feedback_delays: tuple[int, ...] = eqx.field(static=True)
    input_scaling: Scaling | None = eqx.field(static=True)
    output_scaling: Scaling | None = eqx.field(static=True)
    # Saturation of the simulated outputs (physical units), a property of an identified model:
    # see `with_output_bounds`. Not a parameter; training ignores it.
    output_bounds: Scaling | None = eqx.field(static=True, default=None)

    def __init__(
        self,
        hidden: int = 10,
        *,
        key: PRNGKeyArray,
        n_in: int = 1,
        n_out: int = 1,
        input_delays=(0, 1),
        feedback_delays=(1, 2),
        input_scaling=None,
        output_scaling=None,
        output_bounds=None,
        dtype=None,
    ):
        """Build a DRN with weights drawn uniformly in +-1/sqrt(fan-in) (as `eqx.nn.Linear`).

        **Arguments:**

        - `hidden`: number m of tanh hidden neurons.
        - `key`: PRNG key for the initial weights.
        - `n_in`, `n_out`: number of input and output channels (one MIMO DRN for both joints: 2, 2).
        - `input_delays`: delays d >= 0 of the inputs p(t - d) fed to the hidden layer
            (paper: (0, 1)).
        - `feedback_delays`: delays d >= 1 of the fed-back outputs c(t - d) (paper: (1, 2)).
        - `input_scaling`, `output_scaling`: optional `(offset, scale)` per channel, not trained:
            the network sees `(u - offset) / scale` and emits `offset + scale * c_net`. `None`: off.
        - `output_bounds`: optional `(lower, upper)` per output channel (physical units): the
            simulated outputs, and so the fed-back ones, are saturated there (see
            `with_output_bounds`). `None`: off.
        - `dtype`: floating dtype of the weights (default: JAX's default float).

        **Returns:**

        The network.
        """
        _check_key("key", key)
        self.hidden = check_positive_int("hidden", hidden)
        self.n_in = check_positive_int("n_in", n_in)
        self.n_out = check_positive_int("n_out", n_out)
        self.input_delays = _as_delays("input_delays", input_delays, 0)
        self.feedback_delays = _as_delays("feedback_delays", feedback_delays, 1)
        self.input_scaling = _as_scaling("input_scaling", input_scaling, self.n_in)
        self.output_scaling = _as_scaling("output_scaling", output_scaling, self.n_out)
        self.output_bounds = _as_bounds("output_bounds", output_bounds, self.n_out)
        try:
            dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
        except TypeError:
            raise TypeError(f"`dtype` must be a floating dtype; got {dtype!r}.") from None
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"`dtype` must be a floating dtype; got {dtype}.")
        m, di, df = (
            self.hidden,
            self.n_in * len(self.input_delays),
            self.n_out * len(self.feedback_delays),
        )
        k1, k3, kb1, k2, kb2 = jax.random.split(key, 5)
        lim1 = 1.0 / math.sqrt(di + df)
        lim2 = 1.0 / math.sqrt(m)
        out_shape = () if self.n_out == 1 else (self.n_out,)
        uni = lambda k, shape, lim: jax.random.uniform(k, shape, dtype, -lim, lim)
        self.w1 = uni(k1, (m, di), lim1)
        self.w3 = uni(k3, (m, df), lim1)
        self.b1 = uni(kb1, (m,), lim1)
        self.w2 = uni(k2, out_shape + (m,), lim2)
        self.b2 = uni(kb2, out_shape, lim2)

    def __check_init__(self):
        if is_concrete((self.w1, self.w3)) and self.w1.ndim == 2:
            di, df = self.n_in * len(self.input_delays), self.n_out * len(self.feedback_delays)
            if self.w1.shape != (self.hidden, di) or self.w3.shape != (self.hidden, df):
                raise ValueError("DRN weights do not match hidden/n_in/n_out/delays.")

    # ----------------------------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        """Number of trainable weights and biases (the length of the vector x of eq. 12)."""
        return sum(int(np.prod(a.shape)) for a in (self.w1, self.w3, self.b1, self.w2, self.b2))

    @property
    def max_input_delay(self) -> int:
        """Largest input delay (rows of `u_init`)."""
        return max(self.input_delays)

    @property
    def max_feedback_delay(self) -> int:
        """Largest feedback delay (rows of `y_init`)."""
        return max(self.feedback_delays)

    def normalise_input(self, u):
        """Inputs in the network's normalised units: (u - offset) / scale."""
        if self.input_scaling is None:
            return u
        off, sc = (jnp.asarray(s, u.dtype) for s in self.input_scaling)
        return (u - off) / sc

    def physical_output(self, c):
        """Outputs in physical units: offset + scale * c (c normalised)."""
        if self.output_scaling is None:
            return c
        off, sc = (jnp.asarray(s, c.dtype) for s in self.output_scaling)
        return off + sc * c

    def normalise_output(self, y):
        """Targets in the network's normalised units: (y - offset) / scale."""
        if self.output_scaling is None:
            return y
        off, sc = (jnp.asarray(s, y.dtype) for s in self.output_scaling)
        return (y - off) / sc

    def with_output_bounds(self, bounds) -> "DRN":
        """A copy whose simulated outputs saturate at `bounds` (the weights are shared).

        A recurrent model fed back its own outputs can leave the range it was trained on and
        then run away (an unstable or far-off branch of the network that no training sample
        visited). Saturating the simulated output, and so the fed-back one, at bounds around
        the training range keeps a free run where the model has evidence, as a physical output
        stays within its limits. Inside the bounds nothing changes. `DRN.__call__` (both modes)
        and `jaxdrn.predict` saturate; training's loss and RTRL derivatives see the network's
        own outputs (`rollout`), so training is unchanged by the bounds.

        **Arguments:**

        - `bounds`: `(lower, upper)`, scalars or one value per output channel in physical
          units, lower < upper; or None to remove them.

        **Returns:** the bounded `DRN` (works on a stacked ensemble too).
        """
        new = copy.copy(self)
        # a static field: the copy shares the weights and only its configuration differs
        object.__setattr__(new, "output_bounds", _as_bounds("bounds", bounds, self.n_out))
        return new

    def saturate(self, c):
        """Normalised outputs c clipped to `output_bounds` (unchanged without bounds)."""
        if self.output_bounds is None:
            return c
        low, high = (self.normalise_output(jnp.asarray(b, c.dtype)) for b in self.output_bounds)
        return jnp.clip(c, low, high)

    def output_weights(self):
        """`w2` as an (n_out, m) matrix, whatever the number of outputs."""
        return self.w2.reshape(self.n_out, self.hidden)

    def output_biases(self):
        """`b2` as an (n_out,) vector, whatever the number of outputs."""
        return self.b2.reshape(self.n_out)

    def input_regressors(self, u, u_init):
        """The delayed-input regressors z_in(t) of every t, (Q, di), from normalised inputs."""
        u = as_signal("u", u, self.n_in, self.w1.dtype)
        u = self.normalise_input(u.astype(self.w1.dtype))
        hist = self.max_input_delay
        if u_init is None:
            pre = jnp.zeros((hist, self.n_in), u.dtype)
        else:
            pre = self.normalise_input(
                as_history("u_init", u_init, hist, self.n_in, u.dtype).astype(u.dtype)
            )
        return self.delayed_inputs(u, pre)

    def delayed_inputs(self, p, p_init):
        """z_in(t) of every t, (Q, di), from normalised inputs p (Q, n_in) and their history
        p_init (max input delay, n_in), most recent first (p_init[k - 1] = p(-k))."""
        hist = self.max_input_delay
        # padded[hist + t] = p(t), so the history goes in front reversed
        padded = jnp.concatenate([p_init[::-1].astype(p.dtype), p], axis=0)
        q = p.shape[0]
        cols = [jax.lax.dynamic_slice_in_dim(padded, hist - d, q, 0) for d in self.input_delays]
        return jnp.concatenate(cols, axis=1)

    def initial_outputs(self, y_init, dtype):
        """The normalised output history c(-1..-h), (h, n_out), from `y_init` (None: zeros)."""
        hist = self.max_feedback_delay
        if y_init is None:
            return jnp.zeros((hist, self.n_out), dtype)
        y_init = as_history("y_init", y_init, hist, self.n_out, dtype)
        return self.normalise_output(y_init.astype(dtype))

    # jaxdrn 0.1's private names, kept for code that used them
    _scale_in = normalise_input
    _scale_out = physical_output
    _unscale_out = normalise_output
    _w2 = output_weights
    _b2 = output_biases
    _c_init = initial_outputs
    _prepare = input_regressors

    def cell(self, z_in, z_fb):
        """One step of eqs. (9)-(11) in normalised units: c(t) from z_in(t) and z_fb(t).

        **Arguments:**

        - `z_in`: delayed inputs, shape (n_in * len(input_delays),).
        - `z_fb`: delayed outputs, shape (n_out * len(feedback_delays),).

        **Returns:**

        C(t), shape (n_out,).
        """
        n = self.w1 @ z_in + self.w3 @ z_fb + self.b1  # eq. (11)
        return self.output_weights() @ jnp.tanh(n) + self.output_biases()  # eqs. (10), (9)

    def __call__(
        self,
        u: Float[Array, "Q ..."],
        *,
        u_init=None,
        y_init=None,
        y: Float[Array, "Q ..."] | None = None,
        mode: str = "parallel",
    ) -> Float[Array, "Q ..."]:
        """Run the network over an input sequence.

        **Arguments:**

        - `u`: inputs, (Q,) or (Q, 1) for one input, (Q, n_in) otherwise.
        - `u_init`: inputs before t = 0, shape (max input delay, n_in) with `u_init[k-1] = p(-k)`;
            default zeros.
        - `y_init`: outputs before t = 0, shape (max feedback delay, n_out) with
            `y_init[k-1] = c(-k)`; default zeros (the paper's p(-1) = c(-1) = c(-2) = 0).
        - `y`: measured outputs; required for `mode="series-parallel"`.
        - `mode`: `"parallel"` (closed loop: the network's own outputs are fed back, a
            free-run simulation) or `"series-parallel"` (teacher forcing: measured outputs are
            fed back, giving one-step-ahead predictions).

        **Returns:**

        Outputs c(t), (Q,) for one output, (Q, n_out) otherwise.
        """
        check_choice("mode", mode, ("parallel", "series-parallel"))
        z_in = self.input_regressors(u, u_init)
        dtype = z_in.dtype
        c0 = self.initial_outputs(y_init, dtype)
        if mode == "series-parallel":
            if y is None:
                raise ValueError("`y` (measured outputs) is required for mode='series-parallel'.")
            yn = self.normalise_output(as_signal("y", y, self.n_out, dtype).astype(dtype))
            if yn.shape[0] != z_in.shape[0]:
                raise ValueError(f"`y` has {yn.shape[0]} samples but `u` has {z_in.shape[0]}.")
            hist = self.max_feedback_delay
            padded = jnp.concatenate([c0[::-1], yn], axis=0)
            q = yn.shape[0]
            cols = [
                jax.lax.dynamic_slice_in_dim(padded, hist - d, q, 0) for d in self.feedback_delays
            ]
            c = self.saturate(jax.vmap(self.cell)(z_in, jnp.concatenate(cols, axis=1)))
        else:
            c = self.rollout(z_in, c0, bounded=True)
        c = self.physical_output(c)
        return c[:, 0] if self.n_out == 1 else c

    def rollout(self, z_in, c0, *, bounded: bool = False):
        """Closed-loop rollout in normalised units from prepared regressors.

        **Arguments:**

        - `z_in`: delayed-input regressors, (Q, n_in * len(input_delays)).
        - `c0`: normalised output history, (max feedback delay, n_out), row k-1 = c(-k).
        - `bounded`: saturate every output at `output_bounds` before it is fed back (the
            simulation `__call__` runs); False (training's forward pass, whose RTRL derivatives
            follow the unsaturated network) ignores them.

        **Returns:**

        Normalised outputs, (Q, n_out).
        """
        # The input part of eq. (11) does not depend on the recurrence: one matmul for all t, so the
        # scan carries only the output history and does m * (df + n_out) work per step.
        a = z_in @ self.w1.T + self.b1
        w3, w2, b2 = self.w3, self.output_weights(), self.output_biases()
        delays = self.feedback_delays
        clip = self.saturate if bounded else (lambda c: c)

        def step(chist, a_t):
            # chist is a tuple (row k-1 = c(t-k)), so the shift below copies nothing
            z_fb = jnp.concatenate([chist[d - 1] for d in delays])
            c = clip(w2 @ jnp.tanh(a_t + w3 @ z_fb) + b2)
            return (c,) + chist[:-1], c

        _, c = jax.lax.scan(step, tuple(c0[k] for k in range(c0.shape[0])), a)
        return c


@functools.cache
def _raw_key_shape() -> tuple[int, ...]:
    # the default PRNG implementation's raw key shape ((2,) for threefry), without allocating
    return tuple(jax.eval_shape(lambda: jax.random.PRNGKey(0)).shape)


def _check_key(name: str, key) -> None:
    """Raise naming `name` unless `key` is one PRNG key: typed, shape (), or raw uint32 data."""
    if not hasattr(key, "dtype") or not hasattr(key, "shape"):
        raise TypeError(f"`{name}` must be a jax.random key; got {type(key).__name__}.")
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        ok, want = key.shape == (), "shape ()"
    else:
        raw = _raw_key_shape()
        ok, want = key.dtype == jnp.uint32 and key.shape == raw, f"raw uint32 of shape {raw}"
    if not ok:
        raise ValueError(
            f"`{name}` must be one jax.random key ({want}); got dtype {key.dtype}, shape "
            f"{tuple(key.shape)} (split a batch of keys and pass one, or use init_ensemble)."
        )


def as_signal(name: str, x, n: int, dtype=None):
    """A (Q, n) array from (Q,) / (Q, n) array-like input, with a named error otherwise.

    `dtype`: the dtype the caller casts to (values overflowing it raise).
    """
    x = as_array(name, x, dtype=dtype)
    if x.ndim == 1 and n == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != n:
        want = "(Q,) or (Q, 1)" if n == 1 else f"(Q, {n})"
        raise ValueError(f"`{name}` must have shape {want}; got shape {tuple(x.shape)}.")
    if x.shape[0] == 0:
        raise ValueError(f"`{name}` is empty; it needs at least one sample.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.zeros(()).dtype)
    check_finite(name, x)
    return x


def as_history(name: str, x, rows: int, n: int, dtype=None):
    """A (rows, n) initial history from (rows,) / (rows, n) input, with a named error otherwise."""
    x = as_array(name, x, dtype=dtype)
    if x.ndim == 1 and n == 1:
        x = x[:, None]
    if x.shape != (rows, n):
        raise ValueError(f"`{name}` must have shape ({rows}, {n}); got shape {tuple(x.shape)}.")
    check_finite(name, x)
    return x


_as_signal = as_signal  # jaxdrn 0.1's private names
_as_init = as_history

_TABLES = {
    # columns: w1_1j, w1_2j, w3_1j, w3_2j, b1_j, w2_j (Tables 1 and 2, as printed)
    1: (
        [
            [0.6756, -0.6968, 1.2764, -1.3655, 8.3455, -0.0014],
            [0.0009, -0.0027, 0.8931, 1.004, 1.7489, 0.0002],
            [0.0002, 0.0002, 0.3327, -0.1527, 0.6613, 4.3376],
            [0.0005, 0.0005, 0.717, -0.3619, 1.9828, 0.3877],
            [0.8378, -0.2689, -2.5506, -4.1931, 2.847, 0.0012],
            [-0.0002, -0.0001, -0.4816, 0.1228, 0.0136, 2.7535],
            [-0.4032, 0.4195, 1.508, -1.7804, -3.0111, 0.0012],
            [-0.5782, 0.5798, 0.5896, -0.1379, 1.3202, -0.0012],
            [-0.0002, -0.0002, -0.3527, 0.1644, 0.885, 4.4162],
            [-0.0002, -0.0001, -0.4971, 0.1476, 0.0085, -2.9235],
        ],
        0.2658,
    ),
    2: (
        [
            [0.7326, 0.7812, 1.3481, 1.8925, 5.0934, 0.065],
            [0.1679, -0.3247, 1.2673, -1.3108, 3.2674, -0.0563],
            [-0.2952, -0.0341, 0.2814, -0.0057, 0.0347, 2.765],
            [0.1275, -0.3714, 1.9159, 0.7096, 3.1207, 0.5184],
            [0.6284, 0.1983, -1.8367, -2.3967, 2.0986, 0.0738],
            [0.0065, -0.0034, -1.3827, 3.2903, -0.9834, 4.9152],
            [-0.6245, 0.8713, 0.3861, -1.9314, 2.9671, 0.0367],
            [-0.9478, 0.2597, -0.2967, -3.1098, -1.4967, 0.06206],
            [-0.0001, -0.0352, 1.3094, 0.3769, 0.9977, -3.496],
            [-0.0782, -0.0017, 2.2001, 0.2394, 0.0192, 1.5031],
        ],
        0.4903,
    ),
}


def paper_drn(which: int, *, dtype=None) -> DRN:
    """The paper's trained networks, Tables 1 and 2, exactly as printed (no scaling).

    **Arguments:**

    - `which`: 1 for DRN 1 (Table 1, b2 = 0.2658) or 2 for DRN 2 (Table 2, b2 = 0.4903).
    - `dtype`: floating dtype of the weights (default: JAX's default float).

    **Returns:**

    A SISO `DRN` with m = 10, input delays (0, 1) and feedback delays (1, 2).
    """
    if which not in _TABLES:
        raise ValueError(f"`which` must be 1 or 2 (Table 1 or 2); got {which!r}.")
    rows, b2 = _TABLES[which]
    t = np.asarray(rows, dtype=np.float64)
    model = DRN(10, key=jax.random.PRNGKey(0), dtype=dtype)
    dt = model.w1.dtype
    return eqx.tree_at(
        lambda d: (d.w1, d.w3, d.b1, d.w2, d.b2),
        model,
        (
            jnp.asarray(t[:, 0:2], dt),
            jnp.asarray(t[:, 2:4], dt),
            jnp.asarray(t[:, 4], dt),
            jnp.asarray(t[:, 5], dt),
            jnp.asarray(b2, dt),
        ),
    )


_CONFIG_FIELDS = ("hidden", "n_in", "n_out", "input_delays", "feedback_delays", "input_scaling",
                  "output_scaling", "output_bounds")  # fmt: skip


def stack_drns(models, *, name: str = "models") -> DRN:
    """Stack a list of DRNs of one configuration on a leading member axis.

    **Arguments:**

    - `models`: a non-empty list or tuple of single (unbatched) `DRN`s.
    - `name`: the argument's name for the messages.

    **Returns:**

    A `DRN` whose arrays have a leading axis of size `len(models)`. Raises TypeError for a
    non-DRN or batched entry, and ValueError naming the first field (hidden size, delays,
    scaling, dtype, ...) in which a member differs from `models[0]`.
    """
    if not isinstance(models, (list, tuple)) or not models:
        raise TypeError(f"`{name}` must be a non-empty list of jaxdrn.DRN or a batched DRN.")
    for i, m in enumerate(models):
        if not isinstance(m, DRN) or m.w1.ndim != 2:
            what = "a batched DRN" if isinstance(m, DRN) else type(m).__name__
            raise TypeError(f"`{name}[{i}]` must be a single jaxdrn.DRN; got {what}.")
    first = models[0]
    for i, m in enumerate(models[1:], start=1):
        for field in _CONFIG_FIELDS:
            a, b = getattr(first, field), getattr(m, field)
            if a != b:
                raise ValueError(
                    f"`{name}[{i}]` differs from `{name}[0]` in `{field}` ({b!r} vs {a!r}); "
                    "the members of an ensemble must share one configuration."
                )
        if m.w1.dtype != first.w1.dtype:
            raise ValueError(
                f"`{name}[{i}]` differs from `{name}[0]` in dtype ({m.w1.dtype} vs "
                f"{first.w1.dtype})."
            )
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *models)
