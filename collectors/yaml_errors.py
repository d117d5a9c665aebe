"""A YAML file that does not parse, in one line naming the file and the place."""

from __future__ import annotations

from pathlib import Path


def read_yaml_file(path: str | Path, what: str = "config file"):
    """``yaml.safe_load`` of a file; a missing file or a parse error is one clear ``ValueError``-family line."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist" if not path.exists() else f"{what} {path} is not a file")
    try:
        return yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid YAML ({yaml_problem(err)})") from err


def yaml_problem(err: Exception) -> str:
    """``yaml.YAMLError`` -> "PROBLEM at line L, column C" (its own text spans several lines)."""
    problem = getattr(err, "problem", None) or (str(err).splitlines() or [type(err).__name__])[0]
    mark = getattr(err, "problem_mark", None)
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else str(problem)
