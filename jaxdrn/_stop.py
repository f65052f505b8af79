"""Why training stopped: `StopReason`, an `eqx.Enumeration` whose entries carry their message.

Inside the compiled loop a stop reason is the entry's int32 code (`StopReason.epochs._value`), so a
whole ensemble's reasons are one integer array. On the host every code becomes a `StopReason` entry
that is also the short text jaxdrn has always printed: `str(result.stop_reason) == "epochs"`, and
`result.stop_reason == "validation"`, `json.dumps`, `print` and sorting keep working as for a plain
string, while `result.stop_reason == jaxdrn.StopReason.validation` and
`isinstance(result.stop_reason, jaxdrn.StopReason)` hold too.
"""

import equinox as eqx
import numpy as np
from equinox._enum import EnumerationItem


class _StopReasonMeta(type(eqx.Enumeration)):
    # host results (`_HostStopReason`, a str) count as entries too
    def __instancecheck__(cls, value):
        return isinstance(value, _HostStopReason) or super().__instancecheck__(value)

    def __getitem__(cls, item) -> str:
        if isinstance(item, _HostStopReason):
            return item.message
        return super().__getitem__(item)


class StopReason(eqx.Enumeration, metaclass=_StopReasonMeta):
    """Why `fit`, `fit_ensemble` or the engine's `train` stopped (the codes 0-6, in this order).

    The entries, with the short text `str()` gives: `running` ("running", not stopped yet),
    `epochs` ("epochs"), `goal` ("goal"), `min_grad` ("min_grad"), `mu_max` ("mu_max"),
    `validation` ("validation") and `non_finite` ("non-finite loss"). `StopReason[item]` or
    `item.message` is the long message.
    """

    running = "training has not stopped yet"
    epochs = "the maximum number of epochs was reached"
    goal = "the training loss reached the goal"
    min_grad = "the gradient norm fell below min_grad"
    mu_max = "the Levenberg-Marquardt damping mu exceeded mu_max"
    validation = "the validation loss did not improve for max_fail epochs in a row"
    non_finite = "the training loss or its gradient became non-finite (the member diverged)"


class _StopEntry(EnumerationItem):
    # An entry that also compares with host results (a plain EnumerationItem raises there).
    def __eq__(self, other):
        if isinstance(other, _HostStopReason):
            return other == self
        return super().__eq__(other)

    def __ne__(self, other):
        if isinstance(other, _HostStopReason):
            return other != self
        return super().__ne__(other)


for _name, _entry in StopReason._name_to_item.items():
    StopReason._name_to_item[_name] = _StopEntry(_entry._value, StopReason)

# The short texts of jaxdrn 0.1, indexed by code: what str() of an entry gives.
STOP_TEXT = ("running", "epochs", "goal", "min_grad", "mu_max", "validation", "non-finite loss")
_NAMES = tuple(StopReason._name_to_item)


class _HostStopReason(str):
    """A concrete `StopReason` entry on the host: the short text as a `str`, plus the code.

    It is a `str` so that printed output, JSON files and `== "validation"` comparisons of jaxdrn
    0.1 stay as they were; it is registered as an `EnumerationItem` of `StopReason` so that it
    compares equal to `StopReason.validation` and passes `isinstance(x, StopReason)`.
    (Equinox's `EnumerationItem` cannot be subclassed by a `str` nor registered virtually.)
    """

    _enumeration = StopReason

    def __new__(cls, code: int):
        self = super().__new__(cls, STOP_TEXT[code])
        self._value = np.asarray(code, np.int32)
        return self

    def __eq__(self, other):
        if isinstance(other, str):
            return str.__eq__(self, other)
        entry = isinstance(other, (EnumerationItem, _HostStopReason))
        if entry and other._enumeration is StopReason:
            return bool(np.asarray(other._value) == self._value)
        return NotImplemented

    def __ne__(self, other):
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    __hash__ = str.__hash__

    def __reduce__(self):  # pickle by code
        return (_HostStopReason, (int(self._value),))

    @property
    def code(self) -> int:
        """The int32 code used inside the compiled loop."""
        return int(self._value)

    @property
    def name(self) -> str:
        """The entry's name in `StopReason` (e.g. `"non_finite"`)."""
        return _NAMES[self.code]

    @property
    def message(self) -> str:
        """The long message of the entry."""
        return StopReason._index_to_message[self.code]

    @property
    def item(self):
        """The `StopReason` entry itself (for use under `jit`)."""
        return StopReason._name_to_item[self.name]


_HOST = tuple(_HostStopReason(c) for c in range(len(STOP_TEXT)))


def stop_reason(code) -> _HostStopReason:
    """The host-side `StopReason` entry of an integer code (or of a concrete entry).

    **Arguments:**

    - `code`: an int (or 0-d integer array) in 0-6, or a concrete `StopReason` entry.

    **Returns:**

    The entry, a `str` subclass whose text is the short reason ("epochs", "non-finite loss", ...).
    """
    if isinstance(code, (EnumerationItem, _HostStopReason)):
        code = np.asarray(code._value)
    return _HOST[int(code)]
