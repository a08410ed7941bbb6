"""Test set-up: the offline PiPER model, headless rendering, and a private cache per session."""

from __future__ import annotations

import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
_menagerie = (REPO.parent / "shared" / "menagerie").resolve()
if "MENAGERIE_ROOT" not in os.environ and _menagerie.is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_menagerie)
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """Render meshes are built once per test session into a temporary cache, so the tests
    exercise the build and never depend on what an earlier run left behind."""
    cache = tmp_path_factory.mktemp("stair_bench_cache")
    os.environ["STAIR_BENCH_CACHE"] = str(cache)
    return cache


def pytest_sessionstart(session: pytest.Session) -> None:
    """One clear failure when the robot model is not reachable, instead of every model test
    paying the downloader's retries before its own error."""
    from stair_bench.errors import ModelNotFoundError
    from stair_bench.robot import load_piper_spec

    try:
        load_piper_spec()
    except ModelNotFoundError as e:
        pytest.exit(f"stair-bench tests need the PiPER model: {e}", returncode=4)
