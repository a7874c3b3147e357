"""How a solve ended: one status code per unit, carried out of the jitted solve as an
`eqx.Enumeration` item (as optimistix's `RESULTS`), each with its message.

    sol = jaxcal.solve(jaxcal.engines.LM(), y, reference)
    Status[sol.status]             # the message: "converged", "not converged: ..."
    status.name(sol.status)        # "converged", "max_steps", ...

Arrays of codes (the batch's `status` column, -1 for a unit that was not fitted) hold
`code(item)`; `name` and `message` take either. An engine may word a status in its own
terms (`AbstractEngine.reason`: the faithful Thin-Shell search "closes its intervals").
"""

from __future__ import annotations

import equinox as eqx
import numpy as np


class Status(eqx.Enumeration):
    converged = "converged"
    max_steps = "not converged: the step limit was reached"
    singular = "not converged: a singular linear system (parameters not determined by the data)"
    diverged = "not converged: the solver diverged"
    nonfinite = "not converged: non-finite values (NaN or inf) during the solve"
    other = "not converged"


#: The status names, in code order (the enumeration's own order of definition).
NAMES = tuple(Status._name_to_item)


def code(item):
    """The integer code of a `Status` item (an int array under jit/vmap). (The one place
    that reads the item's value: equinox keeps it private.)"""
    return item._value


def name(s) -> str:
    """The name of a status (item or integer code) on the host."""
    c = int(np.asarray(code(s) if isinstance(s, eqx.Module) else s))
    return NAMES[c]


def message(s) -> str:
    """The message of a status (item or integer code) on the host."""
    return Status[getattr(Status, name(s))]


#: optimistix's results, by name, and the status each becomes.
_FROM_OPTIMISTIX = (
    ("successful", "converged"),
    ("max_steps_reached", "max_steps"),
    ("nonlinear_max_steps_reached", "max_steps"),
    ("singular", "singular"),
    ("breakdown", "singular"),
    ("conlim", "singular"),
    ("nonlinear_divergence", "diverged"),
    ("nonfinite", "nonfinite"),
    ("nonfinite_input", "nonfinite"),
)


def from_optimistix(result) -> Status:
    """The `Status` of an optimistix `RESULTS` item (traced); results not listed in
    `_FROM_OPTIMISTIX` are `other`. (optimistix is imported here, when a solve is traced:
    reading a status on the host does not load it.)"""
    import optimistix as optx

    out = Status.other
    for optx_name, ours in reversed(_FROM_OPTIMISTIX):
        if hasattr(optx.RESULTS, optx_name):
            out = Status.where(result == getattr(optx.RESULTS, optx_name), getattr(Status, ours), out)
    return out
