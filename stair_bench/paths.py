"""Where stair-bench keeps files it builds once per machine (render meshes, pre-trained encoders).

The cache is outside the source tree so a regular `pip install .` works read-only; set
STAIR_BENCH_CACHE to move it (CI and tests point it at a temporary folder).
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable, Iterator


def cache_dir() -> pathlib.Path:
    """The per-machine cache folder, created on first use."""
    root = os.environ.get("STAIR_BENCH_CACHE")
    if root:
        path = pathlib.Path(root)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
        path = pathlib.Path(base) / "stair_bench"
    path.mkdir(parents=True, exist_ok=True)
    return path


def asset_path(*parts: str) -> pathlib.Path:
    """A file under the project's `assets/` folder, from a source checkout or an installed wheel.

    The wheel installs `assets/` inside the package as `stair_bench/assets` (see
    pyproject.toml); a checkout or editable install has it beside the package.
    """
    package = pathlib.Path(__file__).resolve().parent
    for root in (package / "assets", package.parent / "assets"):
        if (root / "platform.toml").is_file():
            return root.joinpath(*parts)
    raise FileNotFoundError(f"stair-bench's assets/ folder is missing beside {package}; reinstall the package")


def presets_dir() -> pathlib.Path:
    """`policies/` at the top of the repository: the built-in policy presets."""
    return pathlib.Path(__file__).resolve().parents[1] / "policies"


def _read_umask() -> int:
    mask = os.umask(0)  # read once, at import: setting it even briefly would race other threads' files
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def umask() -> int:
    """This process's umask, as read at import (the mode new files and folders should get)."""
    return _UMASK


def atomic_write(path: pathlib.Path, write: Callable[[pathlib.Path], None]) -> None:
    """Call `write(tmp)` and move tmp onto `path`, so readers never see a half-written file.

    Several worker processes may build the same cache entry at once; each writes its own
    temporary file and the last rename wins with identical content.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    tmp_path = pathlib.Path(tmp)
    try:
        write(tmp_path)
        os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes it 0600; the file is the user's, as open() makes it
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_folder(out: pathlib.Path) -> Iterator[pathlib.Path]:
    """Build a folder of outputs (a report, a dataset) in a hidden temporary sibling of `out`,
    then put it in `out`'s place whole: a reader sees the old folder or the new one, never a
    mix, and two writers of one `out` leave one of their folders, complete. Raised inside the
    block, nothing is published and the temporary folder is removed. The caller decides first
    whether `out` may be replaced."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
        tmp.chmod(0o777 & ~_UMASK)  # mkdtemp's 0700 would stay on the published folder
        for _ in range(8):  # another writer may publish between the two renames: replace theirs
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            with contextlib.suppress(FileNotFoundError):
                out.rename(old)
            try:
                tmp.rename(out)
                break
            except OSError:  # `out` reappeared (non-empty) in between
                continue
            finally:
                shutil.rmtree(old, ignore_errors=True)
        else:
            raise OSError(f"could not publish {out}: another writer kept replacing it")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
