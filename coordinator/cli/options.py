"""Click parameter types that several phalanx commands share."""
from __future__ import annotations

import click


class SpinMs(click.ParamType):
    """``--spin-ms``: milliseconds, or "auto" (None: the process decides, common.netpoll)."""

    name = "MS|auto"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        from common.netpoll import parse_spin_ms  # zmq only where the option is used

        try:
            return parse_spin_ms(value)
        except ValueError as e:
            self.fail(str(e), param, ctx)


SPIN_MS = SpinMs()
