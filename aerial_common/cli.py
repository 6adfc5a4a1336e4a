"""What every CLI of the project shares: user errors become one red line and a non-zero exit."""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from aerial_common.errors import UserError

F = TypeVar("F", bound=Callable[..., Any])


def finite_option(option: str, value: float | None) -> float | None:
    """`value` of a float command-line option, or a UserError naming `option` when it is NaN or ±inf
    (click parses "nan" and "inf" as floats, and NaN passes every range check)."""
    if value is not None and not math.isfinite(value):
        raise UserError(f"{option} {value!r} is not a finite number")
    return value


def user_errors(fn: F) -> F:
    """Wrap a typer command: a UserError prints `error: <message>` on stderr and exits with its code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(exc.exit_code) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None

    return wrapper  # type: ignore[return-value]
