import os

# ManiSkill prints a warning per env for robots outside a task's list; keep test logs readable.
os.environ.setdefault("MS_LOG_LEVEL", "error")
