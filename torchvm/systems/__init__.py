"""Closed-loop example systems (closed-loop system protocol, see ``docs/INTERFACES.md``)."""

from .pd_cart import PDCart

__all__ = ["PDCart"]
