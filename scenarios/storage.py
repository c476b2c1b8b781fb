"""Prepared datasets on disk: memory-mapped tensors per split, a manifest, atomic writes.

Layout of a prepared dataset ``DIR``::

    DIR/manifest.json          # written last; without it nothing loads
    DIR/<split>/meta.jsonl     # one line per scenario: ScenarioMeta fields + dt
    DIR/<split>/tensors/       # a TensorDict memmap folder (meta.json + one <field>.memmap per field)

Every tensor field of :class:`~rectify.scenarios.schema.Scenario` is stored ``[N, ...]`` padded to
the split's largest size of each dimension (``A, T, L, P, G, V, H, Wb``) with the padding of
:meth:`Scenario.stack`; two extra tensors record each scenario's own sizes (``_sizes [N, 8]``)
and time step (``_dt [N]`` float64), so :meth:`ScenarioSet.__getitem__` returns a scenario with
exactly the shapes it was written with and :meth:`ScenarioSet.batch` pads only to the batch's
largest sizes.

``manifest.json``::

    {"format_version": 1, "schema_version": 1, "source": "synthetic", "eval_split": "test",
     "splits": {"train": 512, ...}, "split_info": {"train": {"max_sizes": {...}, "dt": 0.5}},
     "config": {...}, "created": "2026-...Z", "rectify_version": "0.1.0",
     "files": {"train/meta.jsonl": {"size": 1234, "sha256": "..."}, ...}}

Writes are atomic: everything goes to a sibling ``DIR.tmp-<random>`` folder, the manifest is
written last, then the folder is renamed to ``DIR``. An exception (or a kill) mid-write leaves at
most a ``*.tmp-*`` folder without a manifest, which never loads as a dataset; an existing ``DIR``
is replaced only once the new one is complete.

Opening checks the format and schema versions and the size of every file (a truncated memmap
would otherwise crash the process with SIGBUS on access), and the SHA-256 of small files;
``open_dataset(path, verify="full")`` also hashes the large tensor files.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from rectify.errors import DatasetError
from rectify.scenarios.schema import (
    _FIELDS,
    _PAD_VALUE,
    SCHEMA_VERSION,
    TENSOR_FIELDS,
    Scenario,
    ScenarioMeta,
)

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# The variable dimensions of the schema, in the column order of ``_sizes``.
SIZE_DIMS: tuple[str, ...] = ("A", "T", "L", "P", "G", "V", "H", "Wb")
SMALL_FILE_BYTES = 8 << 20  # files up to this size are hashed on every open
CHUNK_SIZE = 256  # scenarios held in memory at once while writing
_HASH_BLOCK = 1 << 22


@dataclass(frozen=True)
class PreparedSplits:
    """What a data source's ``prepare_splits(args)`` returns, ready for :func:`write_dataset`.

    Attributes:
        source: data source name (``"synthetic"``, ``"nuscenes"``, ...).
        splits: split name -> scenarios (single, unbatched). May be lazy iterables (generators),
            consumed exactly once while writing.
        eval_split: the split that commands use when ``--split`` is omitted; must be in ``splits``.
        config: JSON-able description of how the data was made (generator config, data root, ...).
    """

    source: str
    splits: Mapping[str, Iterable[Scenario]]
    eval_split: str
    config: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"PreparedSplits.source must be a non-empty string, got {self.source!r}")
        if not self.splits:
            raise ValueError("PreparedSplits.splits must name at least one split")
        for name in self.splits:
            if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
                raise ValueError(f"PreparedSplits.splits: invalid split name {name!r}")
        if self.eval_split not in self.splits:
            raise ValueError(f"PreparedSplits.eval_split {self.eval_split!r} is not one of the splits "
                             f"{sorted(self.splits)}")
        try:
            json.dumps(self.config)
        except (TypeError, ValueError) as e:
            raise ValueError(f"PreparedSplits.config must be JSON-serialisable: {e}") from e


# ---------------------------------------------------------------------------------------- writing
def write_dataset(out_dir: str | Path, prepared: PreparedSplits, *, progress: bool = True,
                  overwrite: bool = False, chunk_size: int = CHUNK_SIZE) -> Path:
    """Write ``prepared`` as a dataset folder at ``out_dir``, atomically; return its path.

    Scenarios stream in: at most ``chunk_size`` of them are held in memory; each full chunk is
    padded and spilled to a temporary file, and the final per-split memmaps (padded to the
    split's max sizes) are filled from those chunks.

    Raises:
        DatasetError: ``out_dir`` exists and ``overwrite`` is False, or it exists and is not a
            prepared dataset (never deleted, even with ``overwrite``); a split yields something
            that is not a single :class:`Scenario`.
    """
    out = Path(out_dir).expanduser().absolute()
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    _check_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f"{out.name}.tmp-{uuid.uuid4().hex[:10]}"
    tmp.mkdir()
    try:
        split_info = {}
        for name, scenarios in prepared.splits.items():
            split_info[name] = _write_split(tmp / name, name, scenarios, progress=progress,
                                            chunk_size=chunk_size)
        files = {}
        for p in sorted(tmp.rglob("*")):
            if p.is_file():
                files[p.relative_to(tmp).as_posix()] = {"size": p.stat().st_size, "sha256": _sha256(p)}
        from rectify import __version__

        manifest = {
            "format_version": FORMAT_VERSION,
            "schema_version": SCHEMA_VERSION,
            "source": prepared.source,
            "eval_split": prepared.eval_split,
            "splits": {name: info["count"] for name, info in split_info.items()},
            "split_info": {name: {k: v for k, v in info.items() if k != "count"}
                           for name, info in split_info.items()},
            "config": prepared.config,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "rectify_version": __version__,
            "files": files,
        }
        _write_json_atomic(tmp / MANIFEST, manifest)
        _check_target(out, overwrite)  # someone may have created it meanwhile
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _check_target(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not overwrite:
        raise DatasetError(f"{out} already exists (pass --overwrite / overwrite=True to replace it)")
    if not out.is_dir():
        raise DatasetError(f"{out} exists and is not a folder; refusing to replace it")
    if any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise DatasetError(f"{out} exists and is not a prepared dataset (no {MANIFEST}); refusing to replace it")


def _swap_into_place(tmp: Path, out: Path) -> None:
    if not out.exists():
        os.replace(tmp, out)
        return
    old = out.parent / f"{out.name}.old-{uuid.uuid4().hex[:10]}"
    os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _sizes_of(s: Scenario) -> list[int]:
    dims: dict[str, int] = {}
    for name, (_, names) in _FIELDS.items():
        for dim, n in zip(names, getattr(s, name).shape):
            dims.setdefault(dim, n)
    return [dims[d] for d in SIZE_DIMS]


def _write_split(folder: Path, split: str, scenarios: Iterable[Scenario], *, progress: bool,
                 chunk_size: int) -> dict:
    """Stream one split into ``folder``; return ``{"count", "max_sizes", "dt"}``."""
    folder.mkdir(parents=True)
    chunk_dir = folder / "_chunks"
    chunk_dir.mkdir()
    chunks: list[tuple[int, int, Path]] = []
    buffer: list[Scenario] = []
    all_sizes: list[list[int]] = []
    dts: list[float] = []
    count = 0

    def spill() -> None:
        if not buffer:
            return
        path = chunk_dir / f"{len(chunks):06d}.pt"
        torch.save({name: _pad_stack([getattr(s, name) for s in buffer], _PAD_VALUE.get(name, 0))
                    for name in TENSOR_FIELDS}, path)
        chunks.append((count - len(buffer), count, path))
        buffer.clear()

    bar = _progress(progress, split, len(scenarios) if hasattr(scenarios, "__len__") else None)
    with open(folder / "meta.jsonl", "w", encoding="utf-8") as meta_file:
        for s in _singles(scenarios, split):
            if s.device.type != "cpu":
                s = s.to("cpu")
            all_sizes.append(_sizes_of(s))
            dts.append(float(s.dt))
            meta_file.write(json.dumps({**s.meta[0].to_dict(), "dt": float(s.dt)}) + "\n")
            buffer.append(s)
            count += 1
            if bar is not None:
                bar.update(1)
            if len(buffer) >= chunk_size:
                spill()
        spill()
    if bar is not None:
        bar.close()

    sizes = torch.tensor(all_sizes, dtype=torch.int64).reshape(count, len(SIZE_DIMS))
    max_sizes = dict(zip(SIZE_DIMS, sizes.max(0).values.tolist())) if count else dict.fromkeys(SIZE_DIMS, 0)
    if count:
        from tensordict import TensorDict

        td = TensorDict(batch_size=[count]).memmap_(folder / "tensors")
        td.make_memmap("_sizes", (count, len(SIZE_DIMS)), dtype=torch.int64)
        td["_sizes"].copy_(sizes)
        td.make_memmap("_dt", (count,), dtype=torch.float64)
        td["_dt"].copy_(torch.tensor(dts, dtype=torch.float64))
        for name in TENSOR_FIELDS:
            dtype, names = _FIELDS[name]
            shape = (count, *(2 if d == "2" else max_sizes[d] for d in names))
            td.make_memmap(name, shape, dtype=dtype)
            if name in _PAD_VALUE:  # new memmaps are zero-filled; other pads are 0/False
                td[name].fill_(_PAD_VALUE[name])
        for start, stop, path in chunks:
            part = torch.load(path, weights_only=True)
            for name, t in part.items():
                td[name][(slice(start, stop), *(slice(0, n) for n in t.shape[1:]))] = t
            path.unlink()
        del td
    shutil.rmtree(chunk_dir)
    uniform_dt = dts[0] if dts and max(dts) - min(dts) < 1e-9 else None
    return {"count": count, "max_sizes": max_sizes, "dt": uniform_dt}


def _singles(scenarios: Iterable[Scenario], split: str) -> Iterator[Scenario]:
    for s in scenarios:
        if not isinstance(s, Scenario):
            raise DatasetError(f"split {split!r} yielded a {type(s).__name__}, expected a Scenario")
        if s.is_batched:
            yield from s.unstack()
        else:
            yield s


def _progress(enabled: bool, split: str, total: int | None):
    if not enabled:
        return None
    from rectify.progress import Progress

    # a bar on a terminal, periodic plain lines in logs (rectify.progress)
    return Progress(total, f"writing {split}", "scn", leave=False)


def _pad_stack(parts: list[torch.Tensor], value: int | float) -> torch.Tensor:
    shape = [max(sizes) for sizes in zip(*(p.shape for p in parts))] if parts[0].dim() else []
    out = torch.full((len(parts), *shape), value, dtype=parts[0].dtype)
    for i, p in enumerate(parts):
        out[(i, *(slice(0, n) for n in p.shape))] = p
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_HASH_BLOCK):
            h.update(block)
    return h.hexdigest()


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------- reading
class ScenarioSet:
    """The scenarios of one split of a prepared dataset, read lazily from memory-mapped files.

    ``len(s)``; ``s[i]`` is a single :class:`Scenario` with exactly the shapes it was written
    with (a copy, not a view of the file); ``s.batch(indices)`` a batch ``[B, ...]`` padded to
    the largest sizes within the batch; iteration yields single scenarios in order.
    """

    def __init__(self, path: Path, name: str, count: int, metas: list[ScenarioMeta], dts: list[float],
                 tensors=None) -> None:
        self.path = path
        self.name = name
        self._count = count
        self._metas = metas
        self._dts = dts
        self._td = tensors
        self._sizes = tensors["_sizes"].clone() if count else torch.zeros(0, len(SIZE_DIMS), dtype=torch.int64)

    def __repr__(self) -> str:
        return f"ScenarioSet({str(self.path)!r}, split={self.name!r}, len={self._count})"

    def __len__(self) -> int:
        return self._count

    def __reduce__(self):
        # pickled by reference (worker processes reopen the memmaps instead of copying data)
        return _reopen_split, (str(self.path.parent), self.name)

    @property
    def sizes(self) -> dict[str, torch.Tensor]:
        """Each scenario's own size per dimension: ``{"A": [N] int64, ...}``."""
        return {d: self._sizes[:, k] for k, d in enumerate(SIZE_DIMS)}

    @property
    def dt(self) -> float | None:
        """The common time step (s), or None when scenarios differ (or the split is empty)."""
        if not self._dts or max(self._dts) - min(self._dts) > 1e-9:
            return None
        return self._dts[0]

    def meta(self, index: int) -> ScenarioMeta:
        return self._metas[self._check_index(index)]

    def _check_index(self, index: int) -> int:
        if not isinstance(index, int) or isinstance(index, bool):
            raise TypeError(f"ScenarioSet indices must be int, got {type(index).__name__}")
        i = index + self._count if index < 0 else index
        if not 0 <= i < self._count:
            raise IndexError(f"index {index} out of range for split {self.name!r} with {self._count} scenarios")
        return i

    def __getitem__(self, index: int) -> Scenario:
        i = self._check_index(index)
        dims = dict(zip(SIZE_DIMS, self._sizes[i].tolist()))
        tensors = {}
        for name in TENSOR_FIELDS:
            _, names = _FIELDS[name]
            sl = (i, *(slice(0, 2 if d == "2" else dims[d]) for d in names))
            tensors[name] = self._td[name][sl].clone().as_subclass(torch.Tensor)
        return self._build(tensors, [i])

    def __iter__(self) -> Iterator[Scenario]:
        for i in range(self._count):
            yield self[i]

    def batch(self, indices: Sequence[int] | torch.Tensor, device: torch.device | str | None = None) -> Scenario:
        """Scenarios ``indices`` as one batch ``[B, ...]``, padded to the batch's max sizes."""
        idx = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        if idx.numel() == 0:
            raise DatasetError(f"{self.path}: ScenarioSet.batch needs at least one index")
        idx = torch.where(idx < 0, idx + self._count, idx)
        if ((idx < 0) | (idx >= self._count)).any():
            raise IndexError(f"indices {indices} out of range for split {self.name!r} with {self._count} scenarios")
        dims = dict(zip(SIZE_DIMS, self._sizes[idx].max(0).values.tolist()))
        tensors = {}
        for name in TENSOR_FIELDS:
            _, names = _FIELDS[name]
            sl = tuple(slice(0, 2 if d == "2" else dims[d]) for d in names)
            # basic slicing first (a view), then the gather: reads only the rows and sizes needed
            tensors[name] = self._td[name][(slice(None), *sl)][idx].as_subclass(torch.Tensor)
        if device is not None:
            tensors = {k: v.to(device) for k, v in tensors.items()}
        return self._build(tensors, idx.tolist(), batched=True)

    def _build(self, tensors: dict[str, torch.Tensor], rows: list[int], batched: bool = False) -> Scenario:
        dts = {self._dts[i] for i in rows}
        if max(dts) - min(dts) > 1e-9:
            raise DatasetError(f"{self.path}: scenarios {rows} of split {self.name!r} have different dt "
                               f"{sorted(dts)}; batch scenarios of one dt")
        return Scenario(dt=self._dts[rows[0]], meta=tuple(self._metas[i] for i in rows), **tensors)


class PreparedDataset:
    """An opened prepared dataset: its manifest and its splits (opened on first use)."""

    def __init__(self, path: Path, manifest: dict) -> None:
        self.path = path
        self.manifest = manifest
        self._open: dict[str, ScenarioSet] = {}

    def __repr__(self) -> str:
        return f"PreparedDataset({str(self.path)!r}, source={self.source!r}, splits={self.splits})"

    @property
    def splits(self) -> dict[str, int]:
        """Split name -> number of scenarios."""
        return dict(self.manifest["splits"])

    @property
    def eval_split(self) -> str:
        return self.manifest["eval_split"]

    @property
    def source(self) -> str:
        return self.manifest["source"]

    @property
    def config(self) -> dict:
        return self.manifest.get("config", {})

    def split(self, name: str | None = None) -> ScenarioSet:
        """The :class:`ScenarioSet` of split ``name`` (``None``: the dataset's ``eval_split``)."""
        name = self.eval_split if name is None else name
        if name not in self.manifest["splits"]:
            raise DatasetError(f"{self.path}: no split {name!r}; available splits: "
                               f"{', '.join(self.manifest['splits'])}")
        if name not in self._open:
            self._open[name] = self._load_split(name)
        return self._open[name]

    def _load_split(self, name: str) -> ScenarioSet:
        count = int(self.manifest["splits"][name])
        folder = self.path / name
        metas, dts = [], []
        try:
            with open(folder / "meta.jsonl", encoding="utf-8") as f:
                for line in f:
                    d = json.loads(line)
                    metas.append(ScenarioMeta.from_dict(d))
                    dts.append(float(d["dt"]))
        except (OSError, ValueError, KeyError) as e:
            raise DatasetError(f"{folder / 'meta.jsonl'}: unreadable scenario metadata ({e}); "
                               f"re-run rectify prepare") from e
        if len(metas) != count:
            raise DatasetError(f"{folder / 'meta.jsonl'}: {len(metas)} lines, manifest says {count} scenarios")
        td = None
        if count:
            from tensordict import TensorDict

            try:
                td = TensorDict.load_memmap(folder / "tensors")
            except Exception as e:  # tensordict raises assorted errors for a bad meta.json
                raise DatasetError(f"{folder / 'tensors'}: cannot open the memory-mapped tensors ({e})") from e
            missing = [k for k in (*TENSOR_FIELDS, "_sizes", "_dt") if k not in td.keys()]
            if missing or td.batch_size != torch.Size([count]):
                raise DatasetError(f"{folder / 'tensors'}: expected {count} scenarios with fields "
                                   f"{list(TENSOR_FIELDS)}; missing {missing}, batch size {list(td.batch_size)}")
        return ScenarioSet(folder, name, count, metas, dts, td)


def _reopen_split(root: str, name: str) -> ScenarioSet:
    return open_dataset(root).split(name)


def open_dataset(path: str | Path, *, verify: str = "sizes") -> PreparedDataset:
    """Open a prepared dataset folder, checking versions and file integrity.

    Args:
        verify: ``"sizes"`` checks every file's size and the SHA-256 of files up to
            :data:`SMALL_FILE_BYTES`; ``"full"`` hashes every file (reads everything once).

    Raises:
        DatasetError: no or unreadable manifest, another format or schema version, a missing,
            truncated or corrupted file.
    """
    if verify not in ("sizes", "full"):
        raise ValueError(f"verify must be 'sizes' or 'full', got {verify!r}")
    root = Path(path).expanduser()
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder (create one with rectify prepare)")
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise DatasetError(f"{root}: not a prepared dataset (no {MANIFEST}; an interrupted "
                           f"rectify prepare leaves none): re-run rectify prepare")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise DatasetError(f"{mpath}: unreadable manifest ({e}): re-run rectify prepare") from e
    if not isinstance(manifest, dict):
        raise DatasetError(f"{mpath}: the manifest is not a JSON object")
    fmt = manifest.get("format_version")
    if fmt != FORMAT_VERSION:
        raise DatasetError(f"{root}: dataset format v{fmt}, this rectify reads v{FORMAT_VERSION}: "
                           f"re-run rectify prepare")
    schema = manifest.get("schema_version")
    if schema != SCHEMA_VERSION:
        raise DatasetError(f"{root}: prepared with schema v{schema}, this rectify reads "
                           f"v{SCHEMA_VERSION}: re-run rectify prepare")
    for key in ("source", "eval_split", "splits", "files"):
        if key not in manifest:
            raise DatasetError(f"{mpath}: the manifest lacks {key!r}: re-run rectify prepare")
    if manifest["eval_split"] not in manifest["splits"]:
        raise DatasetError(f"{mpath}: eval_split {manifest['eval_split']!r} is not a split")
    for rel, info in manifest["files"].items():
        f = root / rel
        if not f.is_file():
            raise DatasetError(f"{f}: missing file of the dataset: re-run rectify prepare")
        size = f.stat().st_size
        if size != info["size"]:
            raise DatasetError(f"{f}: truncated or corrupted ({size} bytes, expected {info['size']}): "
                               f"re-run rectify prepare")
        if "sha256" in info and (verify == "full" or size <= SMALL_FILE_BYTES) and _sha256(f) != info["sha256"]:
            raise DatasetError(f"{f}: corrupted (checksum mismatch): re-run rectify prepare")
    return PreparedDataset(root, manifest)
