"""Reading demonstration files, with clear errors for damaged, foreign or other-schema files."""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stair_bench.data.schema import DEMO_ATTRS, FILE_ATTRS, FRAME_KEYS, SCHEMA, DatasetError
from stair_bench.robot import CAMERAS


def open_demo_file(path: str | os.PathLike) -> h5py.File:
    """Open a stair-bench demo file read-only, or raise a DatasetError that says what is wrong."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file; write one with `stair-bench generate`")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(
            f"{path}: not a readable HDF5 file ({e.__class__.__name__}: {str(e).splitlines()[0]}); "
            "it is damaged or not a stair-bench dataset: regenerate it with `stair-bench generate`"
        ) from None
    schema = f.attrs.get("schema")
    if schema is None or "data" not in f:
        f.close()
        raise DatasetError(f"{path}: an HDF5 file, but not a stair-bench demo file (no 'schema' attribute or 'data')")
    if schema != SCHEMA:
        f.close()
        raise DatasetError(
            f"{path}: written with schema {schema!r}; this stair-bench reads {SCHEMA!r}: regenerate the file"
        )
    missing = [a for a in FILE_ATTRS if a not in f.attrs]
    if missing:
        f.close()
        raise DatasetError(f"{path}: lacks the file attributes {missing}; it is damaged or foreign: regenerate it")
    return f


def header_mismatch(have: Any, want: Any, key: str) -> str | None:
    """The first setting in which a recorded header differs from the wanted one, as
    "key = have (wanted: want)", or None; nested settings are named by their path."""
    if isinstance(want, dict) and isinstance(have, dict):
        for k in sorted(want.keys() | have.keys(), key=lambda k: (k == "camera_rig", k)):  # the rig last: other
            # differences (seed, image size) say more about an old file than its missing rig record
            found = header_mismatch(have.get(k), want.get(k), f"{key}.{k}")
            if found:
                return found
        return None
    return None if have == want else f"{key} = {json.dumps(have)} (wanted: {json.dumps(want)})"


def recorded_header(f: h5py.File, keys) -> dict[str, Any]:
    """The file attributes `keys`, JSON-decoded where the writer encoded them."""
    out = {}
    for key in keys:
        value = f.attrs.get(key)
        if isinstance(value, str) and value[:1] in "{[":
            value = json.loads(value)
        out[key] = value.item() if isinstance(value, np.generic) else value
    return out


def check_header(f: h5py.File, path: Path, header: dict[str, Any], fix: str | None = None) -> None:
    """The file was written with this header's task, style and generator config (so it may be
    resumed, or trained on); otherwise a one-line DatasetError naming the first difference."""
    have = recorded_header(f, header)
    for key, want in header.items():
        want = want if isinstance(want, str) else json.loads(json.dumps(want))  # as the file holds it
        found = header_mismatch(have[key], want, key)
        if found:
            why = next((h for k, h in HEADER_HINTS.items() if found.startswith(k)), "")
            raise DatasetError(
                f"{path} was generated with {found}{why}; "
                + (fix or "use another --out folder or delete the file to start over")
            )


#: What a difference in a header setting means, for the error that names it.
HEADER_HINTS = {
    "config.camera_rig": " (its images come from another camera rig: the cameras or the room in"
    " assets/platform.toml changed since, or the file predates the record)",
    "config.demonstrator": " (an older demonstrator: its demos are not what this version records,"
    " see DEMONSTRATOR_VERSION in stair_bench/demos/demonstrator.py)",
}


def is_image(ds: h5py.Dataset) -> bool:
    return ds.ndim == 4 and ds.name.split("/")[-2] == "obs"


def array_checksums(group: h5py.Group, arrays: dict[str, np.ndarray] | None = None) -> dict[str, int]:
    """CRC-32 of each non-image array of a demo group (its C-order bytes), from `arrays` where
    given (already read) or from the file."""
    out: dict[str, int] = {}

    def visit(key: str, ds) -> None:
        if isinstance(ds, h5py.Dataset) and not is_image(ds):
            value = arrays[key] if arrays is not None and key in arrays else ds[()]
            out[key] = zlib.crc32(np.ascontiguousarray(value).tobytes())

    group.visititems(visit)
    return out


def verify_group(group: h5py.Group) -> str | None:
    """Why a demo group cannot be trusted (None: it can): an array that differs from its
    recorded checksum, or an image stream that does not decompress (zlib checks its own)."""
    try:
        recorded = group.attrs.get("checksums")
        if recorded is not None:
            want, have = json.loads(recorded), array_checksums(group)
            bad = sorted(k for k in want if have.get(k) != want[k])
            if bad:
                return f"{bad[0]} does not match its checksum"
        images = []
        group.visititems(lambda key, ds: images.append(ds) if isinstance(ds, h5py.Dataset) and is_image(ds) else None)
        for ds in images:
            ds[()]
    except (OSError, ValueError, KeyError) as e:
        return f"unreadable ({e})"
    return None


class DemoFile:
    """A demo file: `len`, `demo(i)` (a dict of numpy arrays), `info(i)` (its attributes)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.file = open_demo_file(self.path)
        self.attrs = dict(self.file.attrs)
        self.names = sorted(self.file["data"], key=lambda n: int(n.split("_")[1]))
        try:
            self.groups = [self.file["data"][n] for n in self.names]
        except KeyError as e:
            raise DatasetError(f"{self.path}: a demo is missing its data ({e}); the file is damaged") from None
        for name, g in zip(self.names, self.groups, strict=True):
            missing = [a for a in DEMO_ATTRS if a not in g.attrs] + [k for k in FRAME_KEYS if k not in g]
            if missing:
                raise DatasetError(f"{self.path}: {name} lacks {missing}; the file is damaged or foreign")
            n = int(g.attrs["num_samples"])
            bad = [k for k in FRAME_KEYS if len(g[k]) != n]
            if bad:
                raise DatasetError(f"{self.path}: {name} has {bad} of a length other than num_samples={n}")

    def __len__(self) -> int:
        return len(self.names)

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.file.close()

    @property
    def task(self) -> str:
        return str(self.attrs["task"])

    @property
    def style(self) -> str:
        return str(self.attrs["style"])

    @property
    def cameras(self) -> list[str]:
        """Image streams, in the platform's order (primary, left_wrist, right_wrist)."""
        obs = self.groups[0]["obs"] if self.groups else {}
        return [c for c in CAMERAS if c in obs and obs[c].ndim == 4]

    def info(self, i: int) -> dict[str, Any]:
        g = self.groups[i]
        out = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items() if k != "checksums"}
        out["key_names"] = json.loads(out.get("key_names", "[]"))
        return out

    def demo(self, i: int, images: bool = True) -> dict[str, np.ndarray]:
        """All per-frame arrays of demo i ("obs/primary", "actions", "phase", ...)."""
        g = self.groups[i]
        out: dict[str, np.ndarray] = {}

        def read(key: str, ds) -> None:
            if isinstance(ds, h5py.Dataset) and (images or not is_image(ds)):
                out[key] = self._read(i, key, ds)

        g.visititems(read)
        self._verify(i, out)
        return out

    def _verify(self, i: int, arrays: dict[str, np.ndarray], only: str | None = None) -> None:
        """Arrays against the checksums the writer recorded (files from before them: none);
        `only`: just that array (read alone)."""
        recorded = self.groups[i].attrs.get("checksums")
        if recorded is None:
            return
        want = json.loads(recorded)
        if only is not None:
            want = {only: want[only]} if only in want else {}
            have = {only: zlib.crc32(np.ascontiguousarray(arrays[only]).tobytes())}
        else:
            have = array_checksums(self.groups[i], arrays)
        bad = sorted(k for k in want if have.get(k) != want[k])
        if bad:
            raise DatasetError(
                f"{self.path}: {self.names[i]}/{bad[0]} does not match its checksum (the file is damaged: "
                "bit rot or a partial copy); regenerate it with `stair-bench generate`"
            )

    def array(self, i: int, key: str) -> np.ndarray:
        """One array of demo i, checked against its recorded checksum (images: zlib's own)."""
        ds = self.groups[i][key]
        out = self._read(i, key, ds)
        if not is_image(ds):
            self._verify(i, {key: out}, only=key)
        return out

    def _read(self, i: int, key: str, ds: h5py.Dataset) -> np.ndarray:
        try:
            return ds[()]
        except OSError as e:  # a gzip chunk that no longer inflates: HDF5's filter fails
            where = f"{self.path}: {self.names[i]}/{key}"
            raise DatasetError(f"{where} cannot be read ({e}); the file is damaged") from None
