"""Predictors for the Ray tests, in a module of their own so that the Ray workers can import
them (the tests folder is put on the workers' PYTHONPATH)."""

import os
from pathlib import Path

from cstr_rs.ray import Predictor

#: Environment variable naming the marker file that `ExitOnce` creates before it exits.
EXIT_MARKER_ENV = "CSTR_TEST_EXIT_MARKER"


class ExitOnce(Predictor):
    """Kills its worker process in the first call of the first actor to get there: the marker
    file, created atomically, tells every later call (of any actor, restarted or not) to run
    normally."""

    def __call__(self, batch):
        marker = Path(os.environ[EXIT_MARKER_ENV])
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return super().__call__(batch)
        os.write(fd, str(list(batch["name"])).encode())
        os.close(fd)
        os._exit(1)  # the worker dies mid-task, as on a crash or a lost node
