"""One process of the data-parallel tests, run by tests/test_distributed.py in a subprocess
(the pytest process itself already has its single CPU device, and a process joins at most one
multi-host run).

    python tests/distributed_worker.py ARGS.json

ARGS.json holds "out", where this process writes its JSON result, and "calls", a list of
train.py command lines (argv lists) run in order through train.py's `main` in this process (so
runs of the same mesh share compiled programs). The result is one `{"code", "stderr"}` per
call: the exit status and the end of what it printed on stderr.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def train_cli():
    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(args_path: str) -> None:
    args = json.loads(pathlib.Path(args_path).read_text())
    sys.path.insert(0, str(ROOT))
    cli = train_cli()
    results = []
    for argv in args["calls"]:
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            code = cli.main(argv)
        results.append({"code": code, "stderr": stderr.getvalue()[-4000:]})
    pathlib.Path(args["out"]).write_text(json.dumps(results))


if __name__ == "__main__":
    main(sys.argv[1])
