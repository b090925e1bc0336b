"""scripts/setup fails loudly and leaves nothing the next run would trust."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _scratch_repo(tmp_path: Path) -> Path:
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copytree(REPO / "scripts", repo / "scripts", dirs_exist_ok=True)
    shutil.copytree(REPO / "requirements", repo / "requirements")
    return repo


def _run_setup(repo: Path, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV"))}
    clean.update(env)
    return subprocess.run(
        ["bash", str(repo / "scripts" / "setup")],
        capture_output=True,
        text=True,
        env=clean,
        timeout=240,
    )


def test_wrong_python_is_named_and_nothing_is_created(tmp_path):
    repo = _scratch_repo(tmp_path)
    fake = tmp_path / "python3.9"
    fake.write_text("#!/bin/sh\necho 3.9\n")
    fake.chmod(0o755)
    result = _run_setup(repo, COSFLY_PYTHON=str(fake))
    assert result.returncode != 0
    assert "3.11 is required" in result.stderr
    assert not (repo / ".venv").exists()
    assert not (repo / "cosfly_env.sh").exists()


def test_unreachable_registry_fails_clearly_and_a_broken_venv_is_rebuilt(tmp_path):
    repo = _scratch_repo(tmp_path)
    # A half-written venv: the interpreter link points nowhere.
    (repo / ".venv" / "bin").mkdir(parents=True)
    (repo / ".venv" / "bin" / "python").symlink_to(tmp_path / "gone" / "python")
    offline = {
        "PIP_CONFIG_FILE": os.devnull,
        "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
        "PIP_NO_CACHE_DIR": "1",
        "PIP_RETRIES": "0",
        "PIP_DEFAULT_TIMEOUT": "2",
    }
    result = _run_setup(repo, **offline)
    assert result.returncode != 0
    assert "broken; recreating" in result.stdout
    assert "package registry" in result.stderr
    # The venv was recreated (a working interpreter) but is not marked as installed,
    # and no env file points users at an unfinished setup.
    assert (repo / ".venv" / "bin" / "python").resolve().exists()
    assert not (repo / ".venv" / ".cosfly-deps").exists()
    assert not (repo / "cosfly_env.sh").exists()
