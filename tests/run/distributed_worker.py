"""One process of the data-parallel tests, run by tests/run/test_distributed.py in a subprocess
(the pytest process itself already has its single CPU device, and a process joins at most one
multi-host run).

    python tests/run/distributed_worker.py ARGS.json

ARGS.json holds "out", where this process writes its JSON result, and "calls", a list of
train.py command lines (argv lists) run in order through train.py's `main` in this process (so
runs of the same mesh share compiled programs), each one optionally preceded by copies to
make first: `{"argv": [...], "copies": [[source, target, step, after], ...]}` waits until the
files `after` exist (other processes' results; at most `WAIT_SECONDS`), then copies the run
directory `source` to `target` without its checkpoints after `step`. The result is one
`{"code", "stderr"}` per call: the exit status and the end of what it printed on stderr.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import pathlib
import shutil
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
WAIT_SECONDS = 1800  # as long as tests/run/test_distributed.py waits for a process


def train_cli():
    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def copy_until(source: pathlib.Path, target: pathlib.Path, step: int) -> pathlib.Path:
    """A copy of the run directory `source` without its checkpoints after `step`: resuming it
    continues from `step`."""
    from vtjax.run import checkpoint

    shutil.copytree(source, target)
    for kind in checkpoint.KINDS:
        for folder in (target / "checkpoints" / kind).iterdir():
            if int(folder.name) > step:
                shutil.rmtree(folder)
    return target


def main(args_path: str) -> None:
    args = json.loads(pathlib.Path(args_path).read_text())
    sys.path.insert(0, str(ROOT))
    cli = train_cli()
    results = []
    for call in args["calls"]:
        argv = call if isinstance(call, list) else call["argv"]
        for source, target, step, after in [] if isinstance(call, list) else call["copies"]:
            deadline = time.monotonic() + WAIT_SECONDS
            while not all(pathlib.Path(path).is_file() for path in after):
                assert time.monotonic() < deadline, f"no result in {WAIT_SECONDS} s: {after}"
                time.sleep(0.5)
            copy_until(pathlib.Path(source), pathlib.Path(target), step)
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            code = cli.main(argv)
        results.append({"code": code, "stderr": stderr.getvalue()[-4000:]})
    pathlib.Path(args["out"]).write_text(json.dumps(results))


if __name__ == "__main__":
    main(sys.argv[1])
