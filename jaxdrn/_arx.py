"""Linear ARX models fitted by least squares: the "best linear model" baseline beside a DRN.

For outputs y (Q, n_y) and inputs u (Q, n_u) the model is, per output channel o,

    y_o(t) = sum_{i=1..na} sum_p A[i-1, o, p] y_p(t-i)
           + sum_{k=0..nb-1} sum_q B[k, o, q] u_q(t-nk-k) + c_o + e_o(t),

so a MIMO ARX lets every output see every output's and input's past; a per-joint (SISO) ARX is
the same code on one column each. Each output channel is its own least-squares problem over the
same regressors (one `lstsq` with n_y right-hand sides). Initial conditions follow the `DRN`
convention: `y_init[k-1] = y(-k)`, `u_init[k-1] = u(-k)`, zeros by default.
"""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._validate import check_finite, check_positive_int


def _as_2d(name: str, x, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be an array of numbers; got {type(x).__name__}.") from None
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or (n is not None and a.shape[1] != n):
        want = "(Q,) or (Q, n)" if n is None else f"(Q, {n})" + (" or (Q,)" if n == 1 else "")
        raise ValueError(f"`{name}` must have shape {want}; got shape {np.shape(x)}.")
    if a.shape[0] == 0:
        raise ValueError(f"`{name}` is empty; it needs at least one sample.")
    check_finite(name, a)
    return a


def _experiments(u, y):
    """Pairs of 2-D float64 arrays from arrays or lists of experiments, with named errors."""
    many = isinstance(u, (list, tuple))
    if many != isinstance(y, (list, tuple)):
        raise TypeError("`u` and `y` must both be arrays or both be lists of experiments.")
    us, ys = (list(u), list(y)) if many else ([u], [y])
    if not us or len(us) != len(ys):
        raise ValueError("`u` and `y` must hold the same, non-zero number of experiments.")
    pairs = []
    for i, (a, b) in enumerate(zip(us, ys, strict=True)):
        tag = f"[{i}]" if many else ""
        a2 = _as_2d(f"u{tag}", a, pairs[0][0].shape[1] if pairs else None)
        b2 = _as_2d(f"y{tag}", b, pairs[0][1].shape[1] if pairs else None)
        if a2.shape[0] != b2.shape[0]:
            raise ValueError(
                f"`u{tag}` has {a2.shape[0]} samples but `y{tag}` has {b2.shape[0]}; "
                "they must have the same length."
            )
        pairs.append((a2, b2))
    return pairs, (np.ndim(ys[0]) == 1)


def _regressors(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int, intercept: bool):
    """Rows [y(t-1..t-na), u(t-nk..t-nk-nb+1), 1] for every t whose lags lie inside the record."""
    start = max(na, nk + nb - 1)
    t = np.arange(start, y.shape[0])
    cols = [y[t - i] for i in range(1, na + 1)] + [u[t - nk - k] for k in range(nb)]
    if intercept:
        cols.append(np.ones((t.size, 1)))
    return np.concatenate(cols, axis=1) if cols else np.zeros((t.size, 0)), y[t]


class ARX(eqx.Module):
    """A linear ARX model (see the module docstring), as returned by `fit_arx`.

    **Attributes:**

    - `A`: output coefficients, shape (na, n_y, n_y); `A[i-1]` multiplies y(t-i).
    - `B`: input coefficients, shape (nb, n_y, n_u); `B[k]` multiplies u(t-nk-k).
    - `c`: constant term per output, shape (n_y,) (zeros without `intercept`).
    - `na`, `nb`, `nk`: the orders and the input delay.
    - `vector`: whether the model was fitted on 1-D signals (then it returns 1-D outputs).
    """

    A: Float[Array, "na ny ny"]
    B: Float[Array, "nb ny nu"]
    c: Float[Array, " ny"]
    na: int = eqx.field(static=True)
    nb: int = eqx.field(static=True)
    nk: int = eqx.field(static=True)
    vector: bool = eqx.field(static=True, default=False)

    @property
    def n_y(self) -> int:
        """Number of output channels."""
        return self.c.shape[0]

    @property
    def n_u(self) -> int:
        """Number of input channels."""
        return self.B.shape[2]

    def _inputs(self, u, u_init):
        u = jnp.asarray(_as_2d("u", u, self.n_u), self.c.dtype)
        hist = self.nk + self.nb - 1
        if u_init is None:
            pre = jnp.zeros((hist, self.n_u), u.dtype)
        else:
            pre = jnp.asarray(_as_2d("u_init", u_init, self.n_u), u.dtype)
            if pre.shape[0] != hist:
                raise ValueError(
                    f"`u_init` must have {hist} rows (nk + nb - 1); got {pre.shape[0]}."
                )
        # padded[hist + t] = u(t); row t of `lagged` holds u(t-nk-k) for k = 0..nb-1
        padded = jnp.concatenate([pre[::-1], u], axis=0)
        q = u.shape[0]
        lagged = [padded[hist - self.nk - k : hist - self.nk - k + q] for k in range(self.nb)]
        return jnp.stack(lagged, axis=1), q  # (Q, nb, n_u)

    def _out(self, y):
        return y[:, 0] if self.vector else y

    def simulate(self, u, *, y_init=None, u_init=None) -> Float[Array, "Q ..."]:
        """Free-run (simulation) output: the model's own past outputs are fed back.

        **Arguments:**

        - `u`: inputs, shape (Q, n_u), or (Q,) for one input.
        - `y_init`: outputs before t = 0, shape (na, n_y) with `y_init[k-1] = y(-k)`; default 0.
        - `u_init`: inputs before t = 0, shape (nk + nb - 1, n_u), `u_init[k-1] = u(-k)`; default 0.

        **Returns:**

        Outputs, shape (Q, n_y), or (Q,) for a model fitted on 1-D signals.
        """
        lagged, _ = self._inputs(u, u_init)
        if y_init is None:
            y0 = jnp.zeros((self.na, self.n_y), self.c.dtype)
        else:
            y0 = jnp.asarray(_as_2d("y_init", y_init, self.n_y), self.c.dtype)
            if y0.shape[0] != self.na:
                raise ValueError(f"`y_init` must have {self.na} rows (na); got {y0.shape[0]}.")
        forced = jnp.einsum("koq,tkq->to", self.B, lagged) + self.c  # the input part, all t at once
        return self._out(_free_run(self.A, forced, y0))

    __call__ = simulate

    def predict(self, u, y, *, y_init=None, u_init=None) -> Float[Array, "Q ..."]:
        """One-step-ahead prediction from the measured past outputs `y`.

        **Arguments:**

        - `u`, `y`: inputs (Q, n_u) and measured outputs (Q, n_y) (1-D for one channel).
        - `y_init`, `u_init`: as for `simulate`.

        **Returns:**

        Predictions of y(t) from y(t-1), ..., u(t-nk), ..., shape as for `simulate`.
        """
        lagged, q = self._inputs(u, u_init)
        y = jnp.asarray(_as_2d("y", y, self.n_y), self.c.dtype)
        if y.shape[0] != q:
            raise ValueError(f"`u` has {q} samples but `y` has {y.shape[0]}.")
        y0 = jnp.zeros((self.na, self.n_y), y.dtype) if y_init is None else jnp.asarray(y_init)
        padded = jnp.concatenate([jnp.reshape(y0, (self.na, self.n_y))[::-1], y], axis=0)
        pred = jnp.einsum("koq,tkq->to", self.B, lagged) + self.c
        for i in range(1, self.na + 1):
            pred = pred + padded[self.na - i : self.na - i + q] @ self.A[i - 1].T
        return self._out(pred)


@jax.jit
def _free_run(A, forced, y0):
    # The output recursion of `ARX.simulate`, compiled once per shape: a bare `lax.scan` holding
    # the coefficients as constants compiled anew for every model (64 times in one quick run of
    # the main job, 13 % of its time).
    def step(hist, f):
        y = f + jnp.einsum("iop,ip->o", A, hist) if A.shape[0] else f
        return (jnp.concatenate([y[None], hist[:-1]]) if A.shape[0] else hist), y

    return jax.lax.scan(step, y0, forced)[1]


def fit_arx(u, y, *, na: int, nb: int, nk: int = 1, intercept: bool = False) -> ARX:
    """Fit a (MIMO) ARX model by linear least squares on the one-step-ahead equation error.

    Only samples whose lags all lie inside their record enter the regression (no assumed initial
    conditions); the problem is solved in float64 with NumPy's `lstsq`, one right-hand side per
    output channel, so each output's coefficients are the least-squares solution for that output.

    **Arguments:**

    - `u`: inputs, shape (Q, n_u) or (Q,), or a list of such arrays (several experiments).
    - `y`: outputs, shape (Q, n_y) or (Q,), or a list matching `u`.
    - `na`: number of past outputs, >= 0 (0 gives an FIR model).
    - `nb`: number of input terms, >= 1.
    - `nk`: input delay in samples, >= 0 (0: y(t) depends on u(t)).
    - `intercept`: also fit a constant term per output.

    **Returns:**

    An `ARX` (parameters in JAX's default float dtype).
    """
    na = check_positive_int("na", na, minimum=0)
    nb = check_positive_int("nb", nb)
    nk = check_positive_int("nk", nk, minimum=0)
    if not isinstance(intercept, bool):
        raise TypeError(f"`intercept` must be a bool; got {intercept!r}.")
    pairs, vector = _experiments(u, y)
    rows = [_regressors(a, b, na, nb, nk, intercept) for a, b in pairs]
    phi = np.concatenate([r[0] for r in rows])
    target = np.concatenate([r[1] for r in rows])
    n_u, n_y = pairs[0][0].shape[1], pairs[0][1].shape[1]
    n_par = phi.shape[1]
    if phi.shape[0] < n_par:
        raise ValueError(
            f"too few samples for ARX(na={na}, nb={nb}, nk={nk}): {phi.shape[0]} usable rows "
            f"for {n_par} coefficients per output; give longer records or lower orders."
        )
    theta, *_ = np.linalg.lstsq(phi, target, rcond=None)  # (n_par, n_y)
    A = theta[: na * n_y].reshape(na, n_y, n_y).transpose(0, 2, 1)
    B = theta[na * n_y : na * n_y + nb * n_u].reshape(nb, n_u, n_y).transpose(0, 2, 1)
    c = theta[-1] if intercept else np.zeros(n_y)
    dtype = jnp.zeros(()).dtype
    return ARX(
        jnp.asarray(A, dtype), jnp.asarray(B, dtype), jnp.asarray(c, dtype), na, nb, nk, vector
    )


def fit_arx_or_none(u, y, *, na: int, nb: int, nk: int, intercept: bool) -> ARX | None:
    """`fit_arx`, or None where the records hold too few samples for these orders: the one
    failure a search over orders expects (any other bad input still raises)."""
    try:
        return fit_arx(u, y, na=na, nb=nb, nk=nk, intercept=intercept)
    except ValueError as err:
        if "too few samples" not in str(err):
            raise
        return None


def _simulate_host(model: ARX, u: np.ndarray, y_init=None, u_init=None) -> np.ndarray:
    """`ARX.simulate` in NumPy float64 (no compile per candidate order): from zero initial
    conditions, or from `y_init` (na, n_y) and `u_init` (nk + nb - 1, n_u), most recent first,
    as `simulate` takes them."""
    A, B, c = (np.asarray(x, np.float64) for x in (model.A, model.B, model.c))
    hist = model.nk + model.nb - 1
    pre = np.zeros((hist, model.n_u)) if u_init is None else np.asarray(u_init, np.float64)
    padded = np.concatenate([pre.reshape(hist, model.n_u)[::-1], u])  # padded[hist + t] = u(t)
    q = u.shape[0]
    forced = c + sum(
        padded[hist - model.nk - k : hist - model.nk - k + q] @ B[k].T for k in range(model.nb)
    )
    y = np.zeros((q + model.na, model.n_y))  # y[na + t] = y(t); the rows before are the past
    if y_init is not None and model.na:
        y[: model.na] = np.asarray(y_init, np.float64).reshape(model.na, model.n_y)[::-1]
    with np.errstate(all="ignore"):  # an unstable candidate may overflow: it then scores -inf
        for t in range(q):
            past = y[t : t + model.na][::-1]  # y(t-1), ..., y(t-na)
            y[model.na + t] = forced[t] + np.einsum("iop,ip->o", A, past)
    return y[model.na :]


def choose_arx(
    u,
    y,
    u_sel,
    y_sel,
    *,
    na=(1, 2, 3, 4),
    nb=(1, 2, 3, 4),
    nk=(0, 1),
    intercept: bool = False,
) -> tuple[ARX, dict]:
    """Choose ARX orders by free-run FIT on a selection record; fit each candidate on (u, y).

    **Arguments:**

    - `u`, `y`: the training record (arrays or lists, as for `fit_arx`).
    - `u_sel`, `y_sel`: the selection (stopping) record, arrays; never the validation record.
    - `na`, `nb`, `nk`: the candidate orders and delays (every combination is tried).
    - `intercept`: as for `fit_arx`.

    **Returns:**

    `(model, scores)`: the candidate with the best mean free-run FIT% over the output channels
    on the selection record, and a dict `{(na, nb, nk): mean FIT%}` of every candidate (a
    candidate that cannot be fitted or whose free run is not finite scores `-inf`).
    """
    from ._metrics import metrics

    y_sel2 = _as_2d("y_sel", y_sel)
    best, best_fit, scores = None, -np.inf, {}
    for a, b, k in itertools.product(na, nb, nk):
        model = fit_arx_or_none(u, y, na=a, nb=b, nk=k, intercept=intercept)
        if model is None:
            scores[(a, b, k)] = -np.inf
            continue
        sim = _simulate_host(model, _as_2d("u_sel", u_sel, model.n_u))
        score = float(np.mean(metrics(y_sel2, sim)["fit"])) if np.all(np.isfinite(sim)) else -np.inf
        scores[(a, b, k)] = score
        if score > best_fit:
            best, best_fit = model, score
    if best is None:
        raise ValueError("no ARX candidate could be fitted; give longer records or lower orders.")
    return best, scores


def drn_from_arx(arx: ARX, model, *, epsilon: float = 1e-3):
    """A DRN that reproduces an ARX model: the linear initialisation of a DRN.

    PNLSS starts from the best linear approximation; a DRN can start from the best ARX model.
    In the network's normalised units the ARX reads c(t) = sum_i A~_i c(t-i) + sum_k B~_k
    u~(t-nk-k) + c~, with A~_i = S_y^-1 A_i S_y, B~_k = S_y^-1 B_k S_u and c~ = S_y^-1 (c +
    sum_i A_i o_y + sum_k B_k o_u - o_y) for the DRN's offsets o and scales S. Hidden neuron o
    (one per output) gets the input and feedback weights epsilon times output o's row of those
    coefficients and bias 0, its output weight 1 / epsilon, and b2 = c~: since
    tanh(epsilon n) / epsilon = n (1 - epsilon^2 n^2 / 3 + ...), eqs. (9)-(11) then give the ARX
    output to a relative error of about epsilon^2 n^2 / 3. The other neurons keep their input
    weights and get output weight 0, so the network's output is the ARX's and training can
    grow them where the data need a nonlinearity.

    **Arguments:**

    - `arx`: the ARX model (physical units, as `fit_arx` returns it), with the DRN's channels.
    - `model`: a DRN (no member axis) that gives the structure, scaling and the other
      neurons' input weights; its delays must cover the ARX's: feedback delays 1..na and input
      delays nk..nk+nb-1, and it needs at least as many hidden neurons as outputs.
    - `epsilon`: the linear neurons' input gain, > 0 (smaller: closer to the ARX).

    **Returns:** a DRN like `model` whose free run is the ARX's free run (to the accuracy above).
    """
    from ._drn import DRN

    if not isinstance(arx, ARX):
        raise TypeError(f"`arx` must be an ARX (from fit_arx); got {type(arx).__name__}.")
    if not isinstance(model, DRN) or model.w1.ndim != 2:
        raise TypeError("`model` must be one DRN (no member axis).")
    if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not epsilon > 0:
        raise ValueError(f"`epsilon` must be a positive number; got {epsilon!r}.")
    if (arx.n_u, arx.n_y) != (model.n_in, model.n_out):
        raise ValueError(
            f"`arx` has {arx.n_u} input(s) and {arx.n_y} output(s); `model` has {model.n_in} "
            f"and {model.n_out}."
        )
    fb, di = model.feedback_delays, model.input_delays
    missing = [i for i in range(1, arx.na + 1) if i not in fb]
    missing += [arx.nk + k for k in range(arx.nb) if arx.nk + k not in di]
    if missing:
        raise ValueError(
            f"`arx` (na={arx.na}, nb={arx.nb}, nk={arx.nk}) needs delays {sorted(set(missing))} "
            f"that `model` (input delays {di}, feedback delays {fb}) lacks."
        )
    if model.hidden < model.n_out:
        raise ValueError(
            f"`model` needs at least {model.n_out} hidden neurons (one per output) to hold the "
            f"ARX; it has {model.hidden}."
        )
    n_in, n_out = model.n_in, model.n_out
    o_u, s_u = (np.zeros(n_in), np.ones(n_in)) if model.input_scaling is None else (
        np.asarray(v, np.float64) for v in model.input_scaling
    )  # fmt: skip
    o_y, s_y = (np.zeros(n_out), np.ones(n_out)) if model.output_scaling is None else (
        np.asarray(v, np.float64) for v in model.output_scaling
    )  # fmt: skip
    A, B, c = (np.asarray(a, np.float64) for a in (arx.A, arx.B, arx.c))
    w1 = np.zeros((n_out, n_in * len(di)))
    w3 = np.zeros((n_out, n_out * len(fb)))
    for i in range(1, arx.na + 1):  # column k * n_out + p multiplies c_p(t - fb[k])
        k = fb.index(i)
        w3[:, k * n_out : (k + 1) * n_out] = A[i - 1] * s_y[None, :] / s_y[:, None]
    for j in range(arx.nb):  # column k * n_in + q multiplies u~_q(t - di[k])
        k = di.index(arx.nk + j)
        w1[:, k * n_in : (k + 1) * n_in] = B[j] * s_u[None, :] / s_y[:, None]
    const = (c + A.sum(axis=0) @ o_y + B.sum(axis=0) @ o_u - o_y) / s_y
    dt = model.w1.dtype
    lin = jnp.arange(n_out)
    w2 = jnp.zeros((n_out, model.hidden), dt).at[lin, lin].set(1.0 / epsilon)
    return eqx.tree_at(
        lambda m: (m.w1, m.w3, m.b1, m.w2, m.b2),
        model,
        (
            model.w1.at[:n_out].set(jnp.asarray(epsilon * w1, dt)),
            model.w3.at[:n_out].set(jnp.asarray(epsilon * w3, dt)),
            model.b1.at[:n_out].set(0.0),
            w2.reshape(model.w2.shape),
            jnp.asarray(const, dt).reshape(model.b2.shape),
        ),
    )
