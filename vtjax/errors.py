"""The base of every error a user can fix: a bad config, run directory, dataset, checkpoint or
lock. Its message names the file, the field and the fix; `vtjax.cli.command` prints it as one
`error:` line and exits with the class's `exit_code`, so no command keeps a list of them."""

from __future__ import annotations


class VtjaxError(Exception):
    """An error a user can fix; the message says what and how."""

    exit_code = 2
