"""Filtered copies of the inputs as extra inputs: a memory the measured states cannot hold.

A wall's heat flux answers its air temperatures through hours of conduction; a rig's sensor
through a thermal mass nobody logged. With only the measured states, a SINDy model has no place
to keep that history. Each listed input ``u`` gains copies ``z_τ`` with ``τ·ż_τ = u − z_τ``
(the same exact discretisation as an actuator lag, :func:`tmscal.signals.lags.first_order_lag`,
from ``z_τ[0] = u[0]``, or run over the logged inputs before a piece), which join the inputs: the model is linear in them, so the sparse fit
and the refinement choose their weights like any term. Unlike an input lag, the input itself
stays. :meth:`SindyModel.to_model` with ``commands=True`` carries each copy as a state.
"""

from __future__ import annotations

import numpy as np

from tmscal.errors import ConfigError
from tmscal.identify.pieces import Piece, Roles
from tmscal.signals.lags import first_order_lag


def copy_name(channel: str, tau: float) -> str:
    """The name of ``channel``'s copy filtered with time constant ``tau`` (s): ``T_o_lp600s``."""
    return f"{channel}_lp{tau:g}s".replace(".", "p").replace("+", "")


def filter_plan(inputs: list[str], channels: list[str], taus: list[float]) -> dict[str, tuple[str, float]]:
    """Copy name -> (input, τ) for every channel and time constant, in model order.

    Raises
    ------
    ConfigError
        A channel is not an input, or a copy's name is already a channel's.
    """
    unknown = [c for c in channels if c not in inputs]
    if unknown:
        raise ConfigError(f"input_filters.channels {unknown} are not inputs of the recipe ({inputs})")
    plan = {copy_name(c, t): (c, float(t)) for c in channels for t in taus}
    taken = [n for n in plan if n in inputs]
    if taken:
        raise ConfigError(f"input_filters: the copies' names {taken} are already inputs")
    return plan


def filtered_roles(roles: Roles, plan: dict) -> Roles:
    """The roles with the copies after the inputs."""
    return Roles(list(roles.states), [*roles.inputs, *plan], list(roles.disturbances), list(roles.outputs))


def apply_filters(pieces: list[Piece], inputs: list[str], plan: dict) -> None:
    """Append each piece's filtered copies to its inputs (in place; ``inputs`` names the columns).

    A copy starts where the logged inputs before the piece (:attr:`Piece.u_lead`, a time
    split's later parts) have brought it, else at rest at the piece's first input.
    """
    if not plan:
        return
    src = [inputs.index(c) for c, _ in plan.values()]
    taus = [t for _, t in plan.values()]
    for p in pieces:
        if p.n < 2:
            p.u = np.hstack([p.u, p.u[:, src]])
            continue
        lead = p.u_lead[:, src] if p.u_lead is not None and len(p.u_lead) else np.zeros((0, len(src)))
        z = first_order_lag(np.vstack([lead, p.u[:, src]]), taus, float(p.t[1] - p.t[0]))[len(lead):]
        p.u = np.hstack([p.u, z])
