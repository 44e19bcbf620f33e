"""The one wrapper of every command's `main`: a `VtjaxError` becomes one `error:` line on stderr
and the error's exit status (2; 1 for a non-finite loss), never a traceback."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

from vtjax.errors import VtjaxError


def command(main: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
    """`main(argv) -> exit status`, with every `VtjaxError` it raises reported as
    `error: <message>` and its `exit_code` returned."""

    @functools.wraps(main)
    def wrapped(argv: list[str] | None = None) -> int:
        try:
            return main(argv)
        except VtjaxError as err:
            print(f"error: {err}", file=sys.stderr)
            return err.exit_code

    return wrapped
