"""Models: the protocol, linearisation, discretisation, simulation and artifacts."""

from tmscal.models.protocol import Model, Signal, signals

__all__ = ["Model", "Signal", "signals"]
