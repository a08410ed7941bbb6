"""A regular (non-editable) install ships assets/ and finds it."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

from tests.conftest import REPO


def test_wheel_ships_assets_and_finds_them(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("stair_bench-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        assert "stair_bench/assets/platform.toml" in names and "stair_bench/assets/paper_results.json" in names
        assert not any(n.startswith("stair_bench/assets/results/") for n in names)  # README figures stay out
        zf.extractall(tmp_path / "site")
    # Import from the unpacked wheel, away from the checkout: assets resolve inside the package.
    code = "import stair_bench.paths as p; print(p.asset_path('platform.toml'))"
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, check=True
    )
    assert out.stdout.strip() == str(tmp_path / "site" / "stair_bench" / "assets" / "platform.toml")
