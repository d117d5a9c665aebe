"""The stage-2 q̂ cache across dataset rebuilds, on real (tiny) episodes and a tiny trained stage 1: the old
file survives a rebuild but is refused as stale; the update tokenizes only new and changed episodes and equals
a full recompute bit for bit; a cache without an episode layout is recomputed in full."""

import contextlib
import io
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import safe_open, save_file

from nativemem_rl.cli import main
from nativemem_rl.collectors.dataset import build_cache
from nativemem_rl.collectors.mcap_episodes import read_metadata
from nativemem_rl.train.token_cache import TokenCacheError, read_token_cache, write_token_cache
from tiny_models import one_thread  # noqa: F401  (module fixture)


@pytest.fixture(scope="module")
def episodes(tiny_run):
    """Three real PutBackBlock episode files at 32x32 of different lengths (episode_000000..2): the session's tiny
    pipeline demonstrations (tests/conftest.py), linked into each test's own folder, never written."""
    files = sorted((tiny_run / "demos").glob("episode_*.mcap"))
    assert len(files) == 3 and len({read_metadata(f)["length"] for f in files}) == 3
    return files


@pytest.fixture(scope="module")
def stage1(tiny_run):
    """A tiny stage 0 -> stage 1 model trained on those episodes: the tiny pipeline's, its memory tokenizer."""
    return tiny_run / "stage1" / "model"


def demos(folder: Path, files) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for path in files:
        os.link(path, folder / path.name)
    return folder


def lengths(cache: Path) -> dict[str, int]:
    return {f["name"]: f["length"] for f in json.loads((cache / "manifest.json").read_text())["files"]}


def cache_tokens(stage1, cache) -> tuple[dict, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["cache-tokens", "--tokenizer", str(stage1), "--data", str(cache), "--no-progress"]) == 0
    lines = out.getvalue().strip().splitlines()
    return json.loads(lines[-1]), lines[0]


def tokens(result: dict, cache: Path) -> torch.Tensor:
    return read_token_cache(result["path"], cache, expect_hash=result["tokenizer_hash"])[0]


def test_an_added_episode_is_the_only_one_tokenized(episodes, stage1, tmp_path):
    folder, cache = demos(tmp_path / "demos", [episodes[0], episodes[2]]), tmp_path / "cache"
    build_cache(folder, cache)
    first = write_token_cache(stage1, cache)
    assert first["computed_rows"] == first["rows"] and first["reused_rows"] == 0
    demos(folder, [episodes[1]])  # sorts between the two: episode_000002's rows move down
    assert build_cache(folder, cache).added == [episodes[1].name]
    assert Path(first["path"]).is_file()  # kept by the rebuild, but stale
    with pytest.raises(TokenCacheError, match="another build"):
        read_token_cache(first["path"], cache, expect_hash=first["tokenizer_hash"])
    update, line = cache_tokens(stage1, cache)
    assert update["computed_rows"] == lengths(cache)[episodes[1].name]
    assert update["reused_rows"] == first["rows"] and update["rows"] == first["rows"] + update["computed_rows"]
    assert f"({update['computed_rows']} computed, {update['reused_rows']} reused)" in line
    incremental = tokens(update, cache)
    again = write_token_cache(stage1, cache)
    assert not again["computed"] and again["computed_rows"] == 0
    full = write_token_cache(stage1, cache, force=True)
    assert full["computed_rows"] == full["rows"] and full["reused_rows"] == 0
    assert torch.equal(incremental, tokens(full, cache))


def test_a_changed_episode_file_is_tokenized_again(episodes, stage1, tmp_path):
    folder, cache = demos(tmp_path / "demos", episodes[:2]), tmp_path / "cache"
    build_cache(folder, cache)
    before, old = tokens(write_token_cache(stage1, cache), cache), lengths(cache)
    (folder / episodes[0].name).unlink()
    shutil.copy(episodes[2], folder / episodes[0].name)  # same name, another episode: another sha256 and length
    assert build_cache(folder, cache).changed == [episodes[0].name]
    update = write_token_cache(stage1, cache)
    assert update["computed_rows"] == lengths(cache)[episodes[0].name]
    assert update["reused_rows"] == lengths(cache)[episodes[1].name]
    incremental = tokens(update, cache)
    assert torch.equal(incremental, tokens(write_token_cache(stage1, cache, force=True), cache))
    moved = lengths(cache)[episodes[0].name]  # episode_000001 now starts here, was at old[episode_000000]
    assert torch.equal(incremental[moved:], before[old[episodes[0].name]:])


def rewrite_metadata(path: str, **changes) -> None:
    """The same q̂ under changed metadata (``key=None`` drops the key)."""
    with safe_open(path, framework="pt") as f:
        meta, q_hat = f.metadata(), f.get_tensor("q_hat")
    meta = {k: v for k, v in {**meta, **changes}.items() if v is not None}
    save_file({"q_hat": q_hat}, path, metadata=meta)


def test_a_cache_without_episode_layout_is_recomputed_in_full(episodes, stage1, tmp_path):
    folder, cache = demos(tmp_path / "demos", episodes[:2]), tmp_path / "cache"
    build_cache(folder, cache)
    first = write_token_cache(stage1, cache)
    rewrite_metadata(first["path"], episodes=None)  # as written before the layout was recorded
    assert not write_token_cache(stage1, cache)["computed"]  # still valid for the build it was made from
    demos(folder, [episodes[2]])
    build_cache(folder, cache)
    update = write_token_cache(stage1, cache)
    assert update["computed_rows"] == update["rows"] and update["reused_rows"] == 0


def test_a_broken_episode_layout_names_the_file_and_key(episodes, stage1, tmp_path):
    folder, cache = demos(tmp_path / "demos", episodes[:1]), tmp_path / "cache"
    build_cache(folder, cache)
    first = write_token_cache(stage1, cache)
    rewrite_metadata(first["path"], episodes=json.dumps([{"name": episodes[0].name, "start": 0}]))
    demos(folder, [episodes[1]])
    build_cache(folder, cache)
    with pytest.raises(TokenCacheError, match="'episodes'") as err:
        write_token_cache(stage1, cache)
    assert first["path"] in str(err.value)
    assert write_token_cache(stage1, cache, force=True)["computed_rows"] == sum(lengths(cache).values())
