"""The YAML files of ``configs/``: stage configs (``train/``), collection configs (``collect/``), the
pipeline's presets (``presets/<name>.yaml``) and ablation variants (``variants.yaml``).

``configs/`` is the one copy, at the top of a checkout; a wheel installs it as the package data
``nativemem_rl/configs/`` (pyproject ``package-dir``). A file found in neither place is an error naming
every path looked at: there is no built-in fallback.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
PRESET_KEYS = {"collect", "common", "stages", "task_episodes", "tasks"}
STAGES = (0, 1, 2)


def roots() -> list[Path]:
    """Where ``configs/`` can be: inside the installed package, then the checkout the package sits in."""
    found = [PACKAGE / "configs"]
    if (PACKAGE.parent / "pyproject.toml").is_file():  # a checkout (or an editable install of one)
        found.append(PACKAGE.parent / "configs")
    return found


def config_file(relative: str | Path) -> Path:
    """The path of ``configs/<relative>``, or FileNotFoundError naming the paths looked at."""
    looked = [root / relative for root in roots()]
    for path in looked:
        if path.is_file():
            return path
    raise FileNotFoundError(f"config file configs/{Path(relative).as_posix()} not found (looked for "
                            + ", ".join(str(p) for p in looked) + "); reinstall the package or restore the file")


def load_yaml(relative: str | Path) -> dict:
    import yaml

    path = config_file(relative)
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top, got {type(data).__name__}")
    return data


def preset_names() -> list[str]:
    """The presets ``configs/presets/*.yaml`` there are (of the first ``configs/`` that has any)."""
    for root in roots():
        names = sorted(p.stem for p in (root / "presets").glob("*.yaml"))
        if names:
            return names
    raise FileNotFoundError("no preset files configs/presets/*.yaml (looked in "
                            + ", ".join(str(r / "presets") for r in roots()) + ")")


def load_preset(name: str) -> dict:
    """``configs/presets/<name>.yaml``: ``collect`` (CollectConfig fields), ``common`` (key=value overrides of
    every stage), ``stages`` ({0, 1, 2}: the overrides of that stage) and optionally ``task_episodes`` and
    ``tasks`` (the mix of ``nativemem base``)."""
    names = preset_names()
    if name not in names:
        raise ValueError(f"--preset must be one of {names}, got {name!r}")
    relative = f"presets/{name}.yaml"
    preset = load_yaml(relative)
    unknown, missing = set(preset) - PRESET_KEYS, {"collect", "common", "stages"} - set(preset)
    if unknown or missing or sorted(preset["stages"]) != list(STAGES):
        raise ValueError(f"{config_file(relative)}: keys {sorted(preset)} (stages {sorted(preset.get('stages', {}))});"
                         f" expected {sorted(PRESET_KEYS)} (task_episodes optional) and stages {list(STAGES)}")
    return preset


def load_variants() -> dict:
    """``configs/variants.yaml``: variant name -> {stage: overrides, skip_stage1, horizon_s}."""
    return load_yaml("variants.yaml")


__all__ = ["config_file", "load_yaml", "preset_names", "load_preset", "load_variants"]
