"""OUT is safe: a run writes only into a new or empty directory or one of its own runs."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import pytest
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.config import ConfigError
from camrl_jax.run_dir import RUN_MARKER, is_run_dir
from camrl_jax.train import train

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import run


def contents(folder: Path) -> dict[str, str]:
    """Every file under `folder` with the SHA-256 of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def user_folder(tmp_path):
    folder = tmp_path / "mine"
    (folder / "data").mkdir(parents=True)
    (folder / "config.json").write_text('{"learning_rate": 3}\n')  # not a run's config.json
    (folder / "results.md").write_text("# my own notes\n")
    (folder / "data" / "x.bin").write_bytes(bytes(range(256)))
    return folder


def test_a_folder_of_other_files_is_refused_and_left_byte_for_byte(user_folder):
    before = contents(user_folder)
    with pytest.raises(ConfigError, match=r"not a camrl_jax run \(config.json, data, results.md\)"):
        train(tiny_train_config(out=str(user_folder)), env=FakeTaskEnv())
    assert contents(user_folder) == before


def test_the_command_line_refuses_it_with_exit_code_2_before_building_anything(user_folder, capsys):
    before = contents(user_folder)
    assert run.main(["--tasks", "mt3", "--envs", "sync", "--out", str(user_folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(user_folder) in err
    assert contents(user_folder) == before


def test_a_file_and_an_uncreatable_directory_are_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a file, not a directory"):
        train(tiny_train_config(out=str(tmp_path / "file")), env=FakeTaskEnv())
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro" / "x").write_text("x")  # blocks the directory: `x` is a file
    with pytest.raises(ConfigError, match="cannot create the run directory"):
        train(tiny_train_config(out=str(tmp_path / "ro" / "x" / "run")), env=FakeTaskEnv())


def test_a_new_or_empty_directory_becomes_a_marked_run(tmp_path):
    (tmp_path / "empty").mkdir()
    for out in (tmp_path / "empty", tmp_path / "new" / "run"):
        cfg = tiny_train_config(out=str(out), epochs=1, steps_per_epoch=2, update_every=2)
        train(cfg, env=FakeTaskEnv())  # (2 updates, op by op)
        assert (out / RUN_MARKER).is_file() and is_run_dir(out)
        assert (out / "metrics.jsonl").exists()


def test_runs_written_before_the_marker_are_recognised(tmp_path):
    (tmp_path / "config.json").write_text('{"config": {}, "task_names": []}')
    assert is_run_dir(tmp_path)
    assert not is_run_dir(tmp_path / "nothing")
