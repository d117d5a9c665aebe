import os

# ManiSkill prints a warning per env for robots outside a task's list; keep test logs readable.
os.environ.setdefault("MS_LOG_LEVEL", "error")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The tiny pipeline on PutBackBlock-v1 (noisy-expert demos with expert labels -> stage 0/1/2), run once."""
    from nativemem_rl.eval.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("tiny_run")
    run_pipeline("PutBackBlock-v1", "tiny", out, progress=False)
    return out
