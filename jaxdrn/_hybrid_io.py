"""Saving and loading a `HybridModel`: its configuration as JSON and a template to fill.

The configuration names the structure of the robot (which M_u terms, inductance), the servo, the
sample time and substeps, the DRN's configuration, and the shape and dtype of every leaf; the
template rebuilds that structure so `eqx.tree_deserialise_leaves` can fill in the values. Robots
holding a `UserTerm` cannot be stored: its callable is code, not data.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._drn import DRN
from ._experiment import PDServo
from ._hybrid import HybridModel
from ._robot import Robot
from ._uncertainty import CoulombFriction, DisturbanceTorque, PayloadVariation, SumOf

KIND = "hybrid"
_TERMS = {c.__name__: c for c in (CoulombFriction, DisturbanceTorque, PayloadVariation)}
_DTYPES = ("float16", "bfloat16", "float32", "float64")


def _term_spec(term):
    if term is None:
        return None
    if isinstance(term, SumOf):
        return {"SumOf": [_term_spec(t) for t in term.terms]}
    name = type(term).__name__
    if _TERMS.get(name) is not type(term):
        raise TypeError(
            f"cannot save a HybridModel whose robot holds a {name} term; only "
            f"{', '.join(_TERMS)} and sums of them can be stored (a UserTerm's callable is code)."
        )
    return name


def _term_of(spec):
    if spec is None:
        return None
    if isinstance(spec, dict) and list(spec) == ["SumOf"] and isinstance(spec["SumOf"], list):
        return SumOf(tuple(_term_of(s) for s in spec["SumOf"]))
    if isinstance(spec, str) and spec in _TERMS:
        return _TERMS[spec]()
    raise ValueError(f"unknown uncertainty term {spec!r} in a hybrid configuration.")


def _drn_config(drn: DRN) -> dict:
    scal = lambda s: None if s is None else [list(v) for v in s]  # noqa: E731
    return {
        "hidden": drn.hidden,
        "feedback_delays": list(drn.feedback_delays),
        "input_scaling": scal(drn.input_scaling),
        "output_scaling": scal(drn.output_scaling),
    }


def hybrid_config(model: HybridModel) -> dict:
    """The static configuration of a `HybridModel` as JSON-friendly values.

    **Arguments:**

    - `model`: the hybrid.

    **Returns:**

    A dict that `hybrid_template` turns back into a model of the same structure.
    """
    if not isinstance(model, HybridModel):
        raise TypeError(f"`model` must be a jaxdrn.HybridModel; got {type(model).__name__}.")
    if model.servo is not None and type(model.servo) is not PDServo:
        raise TypeError("only a HybridModel with a PDServo (or no servo) can be saved.")
    leaves = jax.tree_util.tree_leaves(model)
    return {
        "uncertainty": _term_spec(model.robot.uncertainty),
        "inductance": bool(model.robot.inductance),
        "servo": None if model.servo is None else "PDServo",
        "dt": model.dt,
        "substeps": model.substeps,
        "drn": _drn_config(model.drn),
        "leaves": [[list(np.shape(x)), str(jnp.asarray(x).dtype)] for x in leaves],
    }


def check_hybrid_config(config) -> dict:
    """Validate a hybrid configuration read from a file (TypeError/ValueError otherwise)."""
    keys = {"uncertainty", "inductance", "servo", "dt", "substeps", "drn", "leaves"}
    if not isinstance(config, dict) or set(config) != keys:
        raise ValueError(f"a hybrid configuration must have the keys {sorted(keys)}.")
    if not isinstance(config["dt"], (int, float)) or not config["dt"] > 0:
        raise ValueError(f"hybrid configuration: invalid dt {config['dt']!r}.")
    if not isinstance(config["substeps"], int) or not 0 < config["substeps"] <= 10_000:
        raise ValueError(f"hybrid configuration: invalid substeps {config['substeps']!r}.")
    if config["servo"] not in (None, "PDServo") or not isinstance(config["inductance"], bool):
        raise ValueError("hybrid configuration: invalid servo or inductance.")
    drn = config["drn"]
    if not isinstance(drn, dict) or not isinstance(drn.get("hidden"), int):
        raise ValueError("hybrid configuration: invalid drn entry.")
    if not 0 < drn["hidden"] <= 4096:
        raise ValueError(f"hybrid configuration: hidden = {drn['hidden']} is out of range.")
    for item in config["leaves"] if isinstance(config["leaves"], list) else [None]:
        ok = isinstance(item, list) and len(item) == 2 and isinstance(item[0], list)
        if (
            not ok
            or item[1] not in _DTYPES
            or not all(isinstance(n, int) and 0 <= n <= 1 << 20 for n in item[0])
        ):
            raise ValueError(f"hybrid configuration: invalid leaf entry {item!r}.")
    return config


def hybrid_template(config: dict) -> HybridModel:
    """A `HybridModel` of the given configuration (arbitrary values), to be filled from a file.

    **Arguments:**

    - `config`: a dict from `hybrid_config`.

    **Returns:**

    The template model.
    """
    config = check_hybrid_config(config)
    drn_cfg = config["drn"]
    dtype = jnp.dtype(config["leaves"][0][1]) if config["leaves"] else jnp.zeros(()).dtype
    robot = Robot(uncertainty=_term_of(config["uncertainty"]), inductance=config["inductance"])
    drn = DRN(
        drn_cfg["hidden"], key=jax.random.PRNGKey(0), n_in=6, n_out=2, input_delays=(0,),
        feedback_delays=tuple(drn_cfg["feedback_delays"]), input_scaling=drn_cfg["input_scaling"],
        output_scaling=drn_cfg["output_scaling"], dtype=dtype,
    )  # fmt: skip
    servo = PDServo() if config["servo"] == "PDServo" else None
    model = HybridModel(robot, key=None, drn=drn, servo=servo, dt=config["dt"],
                        substeps=config["substeps"])  # fmt: skip
    leaves, treedef = jax.tree_util.tree_flatten(model)
    if len(leaves) != len(config["leaves"]):
        raise ValueError("hybrid configuration: the leaf list does not match the structure.")
    # unflattening skips the constructors' checks, so zero-filled leaves of the stored shapes
    # are fine here; the file's values replace them
    fresh = [jnp.zeros(tuple(s), jnp.dtype(d)) for s, d in config["leaves"]]
    return jax.tree_util.tree_unflatten(treedef, fresh)


def register() -> None:
    """Teach `save_model`/`load_model` the hybrid (kind `"hybrid"`); done when this module loads."""
    from . import _io

    _io.register_model_kind(
        KIND, HybridModel, config=hybrid_config, template=hybrid_template,
        check=check_hybrid_config,
    )  # fmt: skip


register()
