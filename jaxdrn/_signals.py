"""Excitation signals for identification: APRBS, random steps, multisine, chirp.

Random signals take an explicit `key` (a `jax.random` key, or an int seed). All are pure JAX, return
shape (Q,) or (Q, channels), and never exceed `amplitude` in magnitude.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._validate import check_finite, check_positive, check_positive_int


def _key(key):
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return jax.random.key(int(key))
    if not hasattr(key, "dtype") or isinstance(key, np.floating):
        # a str, float or None would otherwise meet JAX's "invalid PRNG key data" error
        raise TypeError(f"`key` must be a jax.random key or an int seed; got {key!r}.")
    return key


def _shape(n_samples, channels):
    n_samples = check_positive_int("n_samples", n_samples)
    if channels is None:
        return n_samples, ()
    return n_samples, (check_positive_int("channels", channels),)


def aprbs(
    key,
    n_samples: int,
    *,
    amplitude: float = 1.0,
    hold_min: int = 20,
    hold_max: int = 80,
    channels: int | None = None,
) -> Float[Array, "Q ..."]:
    """An amplitude-modulated pseudo-random binary sequence (APRBS).

    Levels are uniform in `[-amplitude, amplitude]`, each held for a random whole number of samples
    in `[hold_min, hold_max]`; channels are independent.

    **Arguments:**

    - `key`: a `jax.random` key or an int seed.
    - `n_samples`: the length Q.
    - `amplitude`: the largest magnitude.
    - `hold_min`, `hold_max`: the shortest and longest hold, in samples.
    - `channels`: number of independent channels, or `None` for shape (Q,).

    **Returns:**

    The signal, shape (Q,) or (Q, channels).
    """
    n, extra = _shape(n_samples, channels)
    check_positive("amplitude", amplitude)
    hold_min = check_positive_int("hold_min", hold_min)
    hold_max = check_positive_int("hold_max", hold_max, minimum=hold_min)
    segments = n // hold_min + 1
    k_hold, k_level = jax.random.split(_key(key))
    holds = jax.random.randint(k_hold, (segments, *extra), hold_min, hold_max + 1)
    levels = jax.random.uniform(k_level, (segments, *extra), minval=-amplitude, maxval=amplitude)
    ends = jnp.cumsum(holds, axis=0)
    idx = jnp.arange(n)
    if extra:
        which = jax.vmap(lambda e: jnp.searchsorted(e, idx, side="right"), in_axes=1, out_axes=1)(
            ends
        )
        return jnp.take_along_axis(levels, which, axis=0)
    return levels[jnp.searchsorted(ends, idx, side="right")]


def random_steps(
    key, n_samples: int, *, amplitude: float = 1.0, hold: int = 50, channels: int | None = None
) -> Float[Array, "Q ..."]:
    """Random steps: uniform levels in `[-amplitude, amplitude]` held for a fixed `hold` samples.

    **Arguments:**

    - `key`: a `jax.random` key or an int seed.
    - `n_samples`: the length Q.
    - `amplitude`: the largest magnitude.
    - `hold`: samples per level.
    - `channels`: number of independent channels, or `None` for shape (Q,).

    **Returns:**

    The signal, shape (Q,) or (Q, channels).
    """
    n, extra = _shape(n_samples, channels)
    check_positive("amplitude", amplitude)
    hold = check_positive_int("hold", hold)
    levels = jax.random.uniform(
        _key(key), (n // hold + 1, *extra), minval=-amplitude, maxval=amplitude
    )
    return levels[jnp.arange(n) // hold]


def multisine(
    key,
    n_samples: int,
    *,
    dt: float,
    amplitude: float = 1.0,
    f_min: float = 0.05,
    f_max: float = 1.0,
    n_freqs: int = 10,
    channels: int | None = None,
) -> Float[Array, "Q ..."]:
    """A random-phase multisine, scaled so its peak magnitude is exactly `amplitude`.

    **Arguments:**

    - `key`: a `jax.random` key or an int seed (draws the phases).
    - `n_samples`: the length Q.
    - `dt`: sample time [s].
    - `amplitude`: the peak magnitude.
    - `f_min`, `f_max`: the frequency band [Hz]; `n_freqs` log-spaced lines in it, equal amplitudes.
    - `channels`: number of independent channels, or `None` for shape (Q,).

    **Returns:**

    The signal, shape (Q,) or (Q, channels).
    """
    n, extra = _shape(n_samples, channels)
    for name, v in (("dt", dt), ("amplitude", amplitude), ("f_min", f_min), ("f_max", f_max)):
        check_positive(name, v)
    n_freqs = check_positive_int("n_freqs", n_freqs)
    if f_max < f_min:
        raise ValueError(f"`f_max` must be >= `f_min`; got f_max={f_max!r} < f_min={f_min!r}.")
    freqs = jnp.geomspace(f_min, f_max, n_freqs)
    phases = jax.random.uniform(_key(key), (n_freqs, *extra), maxval=2 * jnp.pi)
    t = jnp.arange(n) * dt
    arg = 2 * jnp.pi * freqs[:, None] * t[None, :]
    s = jnp.sin(arg.reshape(n_freqs, n, *([1] * len(extra))) + phases[:, None]).sum(axis=0)
    return amplitude * s / jnp.max(jnp.abs(s), axis=0)


def chirp(
    n_samples: int,
    *,
    dt: float,
    amplitude: float = 1.0,
    f0: float = 0.05,
    f1: float = 1.0,
    phase: float = 0.0,
) -> Float[Array, " Q"]:
    """A linear sine sweep from `f0` to `f1` over the record (deterministic; no key needed).

    **Arguments:**

    - `n_samples`: the length Q.
    - `dt`: sample time [s].
    - `amplitude`: the peak magnitude.
    - `f0`, `f1`: start and end frequencies [Hz].
    - `phase`: initial phase [rad].

    **Returns:**

    The signal, shape (Q,).
    """
    n = check_positive_int("n_samples", n_samples)
    for name, v in (("dt", dt), ("amplitude", amplitude), ("f0", f0), ("f1", f1)):
        check_positive(name, v)
    check_finite("phase", phase)
    t = jnp.arange(n) * dt
    duration = n * dt
    return amplitude * jnp.sin(2 * jnp.pi * (f0 * t + 0.5 * (f1 - f0) / duration * t**2) + phase)
