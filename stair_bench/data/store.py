"""Writing demonstration files: robomimic-like HDF5, safe against interruption.

Layout of `DIR/<task>/<style>.h5` (schema `SCHEMA`):

    attrs: schema, task, style, config (JSON), versions (JSON), attempts, failed_seeds, episodes
    data/demo_<i>/
        attrs: task, style, seed, attempt, success, offset, num_samples, key_names,
               checksums (JSON: CRC-32 of every array but the images, whose gzip chunks carry
               zlib's own Adler-32; both are checked on read, so bit rot is an error)
        obs/<camera>          (T, S, S, 3) uint8, one compressed chunk per frame
        obs/qpos              (T, 14) float32   obs/gripper_width (T, 2) float32
        actions               (T, 14) float32   the env's joint targets
        phase                 (T,) uint8        0 transport, 1 alignment (the task's test)
        key_conditions        (T, K) uint8      key_moment (T,) uint8: a condition flipped
        pose_error            (T, 4) float32    dx, dy, dz [m], angle [rad] to the target
        states                (T, n) float64    mj_getState(mjSTATE_INTEGRATION): exact replay
        final_state           (n,) float64      the state after the last action

Why it survives Ctrl-C and kill -9: while a run is in progress each finished demo is its own
file in `<style>.h5.parts/`, written under a temporary name and renamed into place, and
`<style>.h5` is a small index of external links to them, itself rewritten by rename after
every demo. Any moment's `<style>.h5` is therefore a valid file holding every finished demo.
When the run completes, the demos are copied into one self-contained file (renamed over the
index) and the parts are removed; a writer that finds a packed file beside its parts (killed
in between) drops the parts. More demos appended to a finished file move it to a hidden
sibling, `.<style>.h5.base`, which the index links: never into the parts folder, so clearing
that folder loses only the demos not yet packed. Temporary files of failed writes are removed, then or at the next
start. One writer at a time: `generate` holds the output's lock (`stair_bench/locks.py`).

A lock file is advice: a person can delete it, or the `.parts/` folder, under a live writer.
So the writer trusts nothing it did not write. Before every change it checks that the file
and the parts folder are as it left them, and that its lock is still the one on disk. It
checks that every part it links exists and holds its demo, when it resumes and again before
it packs. Anything else stops it in one line, with nothing changed, and names `repair`:
`stair-bench repair FILE` keeps the intact demos, checked against their checksums.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import re
import shutil
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stair_bench.data.reader import array_checksums, check_header, open_demo_file
from stair_bench.data.schema import DEMO_ATTRS, SCHEMA, DatasetError

__all__ = ["SCHEMA", "DatasetError", "DemoWriter", "parts_dir", "repair"]
_POOL = ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1)))
IMAGE_COMPRESSION = {"compression": "gzip", "compression_opts": 1}  # fast; ~3x on renders


def parts_dir(path: Path) -> Path:
    return path.with_name(path.name + ".parts")


@contextlib.contextmanager
def _atomic_h5(path: Path, in_memory: bool = True) -> Iterator[h5py.File]:
    """An h5py.File written at a temporary name and renamed onto `path` when the block ends;
    a failure (a full disk, an error) removes the temporary file and leaves `path` as it was.

    With `in_memory` (parts and indexes: one demo at most) HDF5 writes into memory and the
    file's bytes reach the disk by a plain write: a full disk is then a clean OSError, where
    HDF5 failing a write inside its own close can crash the process. The pack (every demo)
    is written by HDF5 itself, after a check that the disk has room for it (`_room_for`)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if in_memory:
            buffer = io.BytesIO()
            with h5py.File(buffer, "w") as f:
                yield f
            with open(tmp, "wb") as out:
                out.write(buffer.getbuffer())
                out.flush()
                os.fsync(out.fileno())
        else:
            with h5py.File(tmp, "w") as f:
                yield f
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _room_for(folder: Path, need: int) -> None:
    """OSError(ENOSPC) before a write of about `need` bytes that the disk has no room for."""
    free = shutil.disk_usage(folder).free
    if free < need * 1.05 + 2**20:
        raise OSError(errno.ENOSPC, f"No space left on device (the pack needs about {need / 1e6:.0f} MB, "
                      f"{free / 1e6:.0f} MB are free)", str(folder))  # fmt: skip


def _write_images(group: h5py.Group, key: str, frames: np.ndarray) -> None:
    """A (T, H, W, 3) uint8 stream as one gzip chunk per frame. The chunks are deflated on
    threads (zlib lets go of the GIL) and stored as they are: the same bytes HDF5's own gzip
    filter would write, readable by any HDF5 reader, in less time on two cores."""
    ds = group.create_dataset(
        key, shape=frames.shape, dtype=np.uint8, chunks=(1, *frames.shape[1:]), **IMAGE_COMPRESSION
    )
    level = IMAGE_COMPRESSION["compression_opts"]
    chunks = list(_POOL.map(lambda f: zlib.compress(f.tobytes(), level), frames))
    for t, chunk in enumerate(chunks):
        ds.id.write_direct_chunk((t, 0, 0, 0), chunk)


def write_demo_group(group: h5py.Group, demo) -> None:
    """One demo's datasets and attributes into `group` (see the module docstring)."""
    for key, value in demo.frames.items():
        if key.startswith("obs/") and value.ndim == 4:
            _write_images(group, key, value)
        elif key == "pose_error":
            group.create_dataset(key, data=value.astype(np.float32))
        else:
            group.create_dataset(key, data=value)
    group.create_dataset("final_state", data=demo.final_state)
    group.attrs["checksums"] = json.dumps(array_checksums(group))
    group.attrs.update(
        task=demo.task,
        style=demo.style,
        seed=demo.seed,
        attempt=demo.attempt,
        index=demo.index,
        success=demo.success,
        offset=demo.offset,
        num_samples=demo.length,
        key_names=json.dumps(list(demo.key_names)),
    )


class DemoWriter:
    """Appends demos to `path` in index order; resumes what an interrupted run left.

    `header` holds the file attributes that must match for a run to resume the file (task,
    style, config); a mismatch is an error, never a silent mix of two configurations.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        header: dict[str, Any],
        extra: dict[str, Any] | None = None,
        guard: Callable[[], None] | None = None,
    ) -> None:
        """`guard` is called before every change (the output's `locks.Lock.check`)."""
        self.path = Path(path)
        self._guard = guard or (lambda: None)
        self.parts = parts_dir(self.path)
        self.header = header
        self.extra = extra or {}  # attributes not checked on resume (package versions)
        self.next_index = 0  # the next generator slot to run
        self._packed = False  # path is a finished, self-contained file
        self.links: list[tuple[str, str]] = []  # (file relative to path's folder, group)
        self.attempts = 0
        self.failed_seeds: list[int] = []
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._remove_temporaries()
        foreign = self._foreign()
        if foreign:
            raise DatasetError(
                f"{self.parts} holds {', '.join(foreign[:3])}, which no writer of {self.path.name} makes: stopped "
                "without touching it; move them elsewhere (or remove the folder) and run again"
            )
        self.base = base_path(self.path)
        if not self.path.exists() and self.base.exists():  # killed after `_unpack` moved it, before the index
            os.replace(self.base, self.path)
        if self.path.exists():
            self._resume()
        self._adopt_parts()
        self._stamp = self._on_disk()

    # --- trusting nothing it did not write -----------------------------------------------------
    def _foreign(self) -> list[str]:
        """What the parts folder holds that no writer of this file makes (its parts, the
        packed file it moves there, temporary files)."""
        if not self.parts.is_dir():
            return []
        ours = re.compile(r"demo_\d+\.h5|packed\.h5|\..*\.tmp")
        return sorted(p.name for p in self.parts.iterdir() if not (p.is_file() and ours.fullmatch(p.name)))

    def _on_disk(self) -> tuple:
        """What this writer left: the file's identity and the parts folder's (by inode)."""
        try:
            st = os.stat(self.path)
            file = (st.st_ino, st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            file = None
        others = []
        for folder in (self.parts, self.base):
            try:
                others.append(os.stat(folder).st_ino)
            except FileNotFoundError:
                others.append(None)
        return file, *others

    def _check(self) -> None:
        """Before a change: the lock still ours, the file and its parts as this writer left them."""
        self._guard()
        if self._on_disk() != self._stamp:
            raise DatasetError(
                f"{self.path} or its {self.parts.name}/ changed while this writer held it (another writer, or a "
                f"removed lock file or folder): stopped without touching it; {repair_hint(self.path)}"
            )

    def _check_parts(self, what: str) -> None:
        for i, (file, group) in enumerate(self.links):
            if not part_intact(self.path.parent / file, group):
                raise DatasetError(
                    f"{self.path}: demo_{i}'s part {file} is missing or damaged, so {what}; {repair_hint(self.path)}"
                )

    def _remove_temporaries(self) -> None:
        """Temporary files of earlier writers of this output (killed, or out of disk): the
        caller holds the output's lock, so none of them is being written."""
        for folder in (self.path.parent, self.parts):
            if folder.is_dir():
                for tmp in folder.glob(f".{self.path.name}.*.tmp" if folder == self.path.parent else ".*.tmp"):
                    tmp.unlink(missing_ok=True)

    # --- resuming ------------------------------------------------------------------------------
    def _resume(self) -> None:
        with open_demo_file(self.path) as f:
            check_header(f, self.path, self.header)
            names = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
            packed = any(f["data"].get(n, getlink=True).__class__ is h5py.HardLink for n in names)
            self.attempts = int(f.attrs["attempts"])
            self.failed_seeds = list(json.loads(f.attrs["failed_seeds"]))
            self.next_index = int(f.attrs["next_index"])
            links = [(f["data"].get(n, getlink=True), n) for n in names]
        if packed:  # a finished file: it becomes the base of an index if more demos are appended
            self._packed = True
            if self.parts.exists():  # killed between the pack's rename and the parts' removal
                shutil.rmtree(self.parts)
            self.base.unlink(missing_ok=True)  # the same: the pack holds the base's demos
            self.links = [(self.base.name, f"/data/{n}") for n in names]
        else:
            self.links = [(link.filename, link.path) for link, _ in links]
            self._check_parts("the file cannot be resumed")

    def _adopt_parts(self) -> None:
        """Part files finished after the index was last written (killed in between)."""
        if self._packed:
            return
        while True:
            i = len(self.links)
            part = self.parts / f"demo_{i}.h5"
            if not part.exists():
                return
            try:
                with h5py.File(part, "r") as f:
                    g = f[f"data/demo_{i}"]
                    ok = all(a in g.attrs for a in DEMO_ATTRS)
                    extra = json.loads(f.attrs.get("run", "{}"))
            except (OSError, KeyError):
                ok = False
            if not ok:  # parts are written by rename, so a bad one is damage or someone else's file
                raise DatasetError(
                    f"{part} is not an intact demo part: stopped without touching it; "
                    + (repair_hint(self.path) if self.path.exists() else "remove it (or the folder) and run again")
                )
            self.attempts += int(extra.get("attempts", 1))
            self.failed_seeds += list(extra.get("failed_seeds", []))
            self.next_index = int(extra.get("next_index", self.next_index + 1))
            self.links.append((f"{self.parts.name}/{part.name}", f"/data/demo_{i}"))
        self._write_index()

    # --- writing -----------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self.links)

    def kept(self) -> str:
        """What an interrupted run leaves (for its error line)."""
        return f"the {self.count} demos finished are kept in {self.path}"

    def _unpack(self) -> None:
        """Before the first change to a finished file: it becomes a part, linked from an index."""
        self._check()
        self.parts.mkdir(exist_ok=True)
        if self._packed:
            os.replace(self.path, self.base)  # beside the file, not in its parts folder: never scratch
            self._packed = False
        self._stamp = self._on_disk()

    def skip(self, index: int, attempts: int, failed_seeds: list[int]) -> None:
        """A generator slot whose every seed failed: counted, and the index rewritten."""
        self._unpack()
        self.attempts += attempts
        self.failed_seeds += failed_seeds
        self.next_index = index + 1
        self._write_index()

    def append(self, demo, attempts: int, failed_seeds: list[int]) -> None:
        """Store one finished demo as the next index (its own part file, then the index)."""
        i = self.count
        self._unpack()
        part = self.parts / f"demo_{i}.h5"
        try:
            with _atomic_h5(part) as f:
                write_demo_group(f.create_group(f"data/demo_{i}"), demo)
                run = {"attempts": attempts, "failed_seeds": failed_seeds, "next_index": demo.index + 1}
                f.attrs["run"] = json.dumps(run)
        except BaseException:  # a full disk, a kill: the part's temporary file is gone; no empty folder either
            with contextlib.suppress(OSError):
                self.parts.rmdir()  # only if empty
            raise
        self.attempts += attempts
        self.failed_seeds += failed_seeds
        self.next_index = demo.index + 1
        self.links.append((f"{self.parts.name}/{part.name}", f"/data/demo_{i}"))
        self._write_index()

    def _attrs(self, f: h5py.File) -> None:
        header = {**self.extra, **self.header}
        f.attrs.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in header.items()})
        f.attrs["next_index"] = self.next_index
        f.attrs["schema"] = SCHEMA
        f.attrs["attempts"] = self.attempts
        f.attrs["failed_seeds"] = json.dumps(self.failed_seeds)
        f.attrs["episodes"] = self.count

    def _write_index(self) -> None:
        self._check()
        with _atomic_h5(self.path) as f:
            self._attrs(f)
            data = f.create_group("data")
            for i, (file, group) in enumerate(self.links):
                data[f"demo_{i}"] = h5py.ExternalLink(file, group)
        self._stamp = self._on_disk()

    def finish(self) -> None:
        """Copy every demo into one self-contained file (renamed over the index); drop the parts."""
        if not self.parts.exists() and self._packed:
            return
        self._check()
        self._check_parts("nothing was packed")
        _room_for(
            self.path.parent, sum((self.path.parent / file).stat().st_size for file in {f for f, _ in self.links})
        )
        with _atomic_h5(self.path, in_memory=False) as f:
            self._attrs(f)
            data = f.create_group("data")
            for i, (file, group) in enumerate(self.links):
                with h5py.File(self.path.parent / file, "r") as src:
                    src.copy(src[group], data, name=f"demo_{i}")
        shutil.rmtree(self.parts)  # a kill before this: the next writer finds the packed file and drops them
        self.base.unlink(missing_ok=True)
        self._packed, self._stamp = True, self._on_disk()


def base_path(path: Path) -> Path:
    """Where a finished file goes while more demos are appended to it (the index at `path`
    links its demos): a hidden sibling, outside the parts folder that a user may clear."""
    return path.with_name(f".{path.name}.base")


def repair_hint(path: Path) -> str:
    return f"once nothing else writes it, `stair-bench repair {path}` keeps its intact demos"


def part_intact(file: Path, group: str) -> bool:
    """Whether `file` opens and holds demo `group` with a demo's attributes and arrays (their
    contents are checked against their checksums when read)."""
    try:
        with h5py.File(file, "r") as f:
            g = f[group]
            return all(a in g.attrs for a in DEMO_ATTRS) and "actions" in g
    except (OSError, KeyError, ValueError):
        return False


def repair(path: str | os.PathLike) -> tuple[int, list[str]]:
    """Rewrite a demo file that a disturbed writer left damaged as one self-contained file of
    its intact demos: those whose part opens and whose arrays match their checksums, in their
    order. The file's own attributes (settings, seeds tried) are kept, so `generate` goes on
    from where it was. Returns (demos kept, what was dropped and why). The caller holds the
    output's lock. A file whose index is unreadable cannot be repaired (its settings are gone)."""
    from stair_bench.data.reader import verify_group

    path = Path(path)
    with open_demo_file(path) as f:
        attrs = dict(f.attrs)
        names = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        links = []
        for n in names:
            link = f["data"].get(n, getlink=True)
            links.append(
                (link.filename, link.path) if isinstance(link, h5py.ExternalLink) else (path.name, f"/data/{n}")
            )
    kept, dropped = [], []
    for name, (file, group) in zip(names, links, strict=True):
        source = path.parent / file
        problem = None if part_intact(source, group) else "its part is missing or damaged"
        if problem is None:
            with h5py.File(source, "r") as src:
                problem = verify_group(src[group])
        if problem:
            dropped.append(f"{name}: {problem}")
        else:
            kept.append((source, group))
    parts = parts_dir(path)
    if not dropped and all(src == path for src, _ in kept) and not parts.exists() and not base_path(path).exists():
        return len(kept), []  # packed and intact: nothing to do
    _room_for(path.parent, sum(src.stat().st_size for src in {src for src, _ in kept}))
    with _atomic_h5(path, in_memory=False) as f:
        f.attrs.update(attrs)
        f.attrs["episodes"] = len(kept)
        if dropped:  # every try is a kept demo or a failed seed: the dropped demos' tries go with them
            failed = json.loads(attrs.get("failed_seeds", "[]"))
            f.attrs["attempts"] = len(kept) + len(failed)
            f.attrs["repaired"] = json.dumps(json.loads(attrs.get("repaired", "[]")) + dropped)
        data = f.create_group("data")
        for i, (source, group) in enumerate(kept):
            with h5py.File(source, "r") as src:
                src.copy(src[group], data, name=f"demo_{i}")
    shutil.rmtree(parts, ignore_errors=True)
    base_path(path).unlink(missing_ok=True)  # its intact demos are in the new file
    return len(kept), dropped
