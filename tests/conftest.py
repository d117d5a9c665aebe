import fcntl
import os
import shutil
from pathlib import Path

# ManiSkill prints a warning per env for robots outside a task's list; keep test logs readable.
os.environ.setdefault("MS_LOG_LEVEL", "error")
# One torch thread in the test process and in every process it starts (CLI runs, env workers, torchrun ranks):
# the tests' tiny models run 3x faster on one thread than on two on this 2-core machine (a query of the tiny
# preset's policy: 14 ms against 39 ms), and the two xdist workers of `make test` share the two cores. Set
# before torch is imported, which reads it once.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def shared_folder(tmp_path_factory, name: str, build) -> Path:
    """The folder ``name``, filled by ``build(folder)`` once per test run and then only read by the tests.

    Under pytest-xdist (``make test`` runs two workers) every worker process has its own session, so a
    session fixture alone would build the folder once per worker; here the first worker to ask builds it
    in the run's common temporary folder under a file lock, and the others wait for it and reuse it. A
    build that raised leaves no folder behind, so the next asker builds it again and sees the same error."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the folder all workers of this run share
    folder, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            try:
                build(folder)
            except BaseException:
                shutil.rmtree(folder, ignore_errors=True)
                raise
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The tiny pipeline on PutBackBlock-v1 (noisy-expert demos with expert labels -> stage 0/1/2), run once."""
    from nativemem_rl.eval.pipeline import run_pipeline

    return shared_folder(tmp_path_factory, "tiny_run",
                         lambda out: run_pipeline("PutBackBlock-v1", "tiny", out, progress=False))
