"""Sequences read lazily, one file (or one row of a memory-mapped array) at a time, so that a
process holds only the batch it works on and each rank opens only the sequences of its shard.

:class:`SequenceShards` knows every sequence's length and label up front (from an index, a
corpus manifest or the arrays' shapes) and reads a sequence's frames ``(T, D)`` on demand:

* a *sequence directory* (:func:`write_sequences`): ``sequences.json`` (dimension, dtype and one
  entry ``{"file", "n_frames", "label"}`` per sequence) and one ``.npy`` file per sequence,
  memory-mapped on reading (``.csv`` and ``.parquet`` entries are read as tables, every column a
  feature);
* an ``.npz`` file of padded ``x (B, T, D)``, ``lengths (B,)`` and optional ``labels (B,)``:
  members stored without compression are memory-mapped (``numpy.savez``), compressed ones are
  read whole (``numpy.savez_compressed``; a ``ValueError`` when ``mmap_required``);
* a corpus directory (:func:`hmm2torch.corpora.io.write_corpus`): the runs of one split, their
  sensor columns the features, read through the corpus readers (CSV through the low-memory
  body parser, Parquet through pyarrow), label 0;
* sequences already in memory (:meth:`SequenceShards.from_arrays`, e.g. the labelled segments
  of a recognition job as views of its runs' features): kept as given, never copied whole.

:meth:`SequenceShards.shard` gives rank ``r`` of ``w`` the sequences ``r, r + w, r + 2w, ...``
(the order of :class:`hmm2torch.training.lightning.ShardSampler`), so the union over ranks is
the corpus, each sequence read by one rank.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from hmm2torch.io_utils import atomic_write_text, check_regular_file, parse_json

INDEX = "sequences.json"
INDEX_FORMAT = "hmm2torch.sequences"
INDEX_VERSION = 1
TABLE_SUFFIXES = (".csv", ".parquet")


@dataclasses.dataclass
class SequenceShards:
    """A set of sequences read one at a time.

    lengths (S,) int64, labels (S,) int64, dim D; ``sources[i]`` is where sequence i lives: a
    file path (``.npy`` / ``.csv`` / ``.parquet``), or ``(array, row)`` for row ``row`` of a
    padded ``(B, T, D)`` array (memory-mapped), or ``(path, columns)`` for a corpus run file, or
    the frames ``(T_i, D)`` themselves (an array in memory). ``dtype``: the frames' dtype as
    stored (float32 or float64). ``allow_nan``: NaN values (missing readings, for models that
    marginalise them) pass the reading check; an infinite value never does."""

    lengths: np.ndarray
    labels: np.ndarray
    dim: int
    sources: list
    dtype: np.dtype = np.dtype(np.float64)
    origin: str = ""
    allow_nan: bool = False

    def __post_init__(self) -> None:
        self.lengths = np.asarray(self.lengths, dtype=np.int64).reshape(-1)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if not (len(self.lengths) == len(self.labels) == len(self.sources)):
            raise ValueError(
                f"{self.origin or 'sequences'}: {len(self.lengths)} lengths, {len(self.labels)} labels and "
                f"{len(self.sources)} sources (expected one of each per sequence)"
            )
        if (self.lengths < 1).any():
            i = int(np.flatnonzero(self.lengths < 1)[0])
            raise ValueError(f"{self.origin or 'sequences'}: sequence {i} has length {int(self.lengths[i])} (< 1)")
        if (self.labels < 0).any():
            raise ValueError(f"{self.origin or 'sequences'}: negative class label")
        self.dtype = np.dtype(self.dtype)

    def __len__(self) -> int:
        return len(self.lengths)

    @property
    def n_frames(self) -> int:
        return int(self.lengths.sum())

    def shard(self, rank: int, world_size: int) -> np.ndarray:
        """Indices of rank ``rank``'s sequences: ``rank, rank + world_size, ...`` (S_r,)."""
        if not (isinstance(world_size, int) and world_size >= 1 and isinstance(rank, int) and 0 <= rank < world_size):
            raise ValueError(f"rank: expected 0 <= rank < world_size, got rank {rank!r} of {world_size!r}")
        return np.arange(rank, len(self), world_size, dtype=np.int64)

    def subset(self, indices: Iterable[int]) -> "SequenceShards":
        """The sequences ``indices`` (in that order), still unread."""
        idx = np.asarray(list(indices), dtype=np.int64)
        return SequenceShards(
            self.lengths[idx],
            self.labels[idx],
            self.dim,
            [self.sources[i] for i in idx],
            self.dtype,
            self.origin,
            self.allow_nan,
        )

    def read(self, i: int) -> np.ndarray:
        """Frames ``(T_i, D)`` of sequence ``i`` in the stored dtype (a memory-mapped view for
        ``.npy`` files and ``.npz`` rows, copied when the caller batches them); a ``ValueError``
        naming the file when its shape or length disagrees with the index or a value is not
        finite."""
        src = self.sources[i]
        T = int(self.lengths[i])
        if isinstance(src, np.ndarray):
            frames, where = src, f"{self.origin or 'sequences'}: sequence {i}"
        elif isinstance(src, tuple) and isinstance(src[0], np.ndarray):
            arr, row = src
            frames, where = arr[row, :T], f"{self.origin}: sequence {row}"
        elif isinstance(src, tuple):
            from hmm2torch.corpora.io import read_table

            path, columns = src
            header, table = read_table(Path(path), list(columns))
            idx = [header.index(c) for c in columns]
            frames, where = table[:, idx], str(path)
        else:
            path = Path(src)
            if path.suffix in TABLE_SUFFIXES:
                from hmm2torch.corpora.io import read_table

                frames = read_table(path)[1]
            else:
                check_regular_file(path)
                try:
                    frames = np.load(path, mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as exc:
                    raise ValueError(f"{path}: not a readable .npy file ({exc})") from exc
            where = str(path)
        if frames.ndim != 2 or frames.shape != (T, self.dim):
            raise ValueError(f"{where}: frames of shape {tuple(frames.shape)}, the index says ({T}, {self.dim})")
        bad = np.isinf(frames) if self.allow_nan else ~np.isfinite(frames)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise ValueError(f"{where}: frame {int(t)}, feature {int(d)}: {frames[t, d]} is not a finite number")
        return frames

    def in_memory(self, indices: Iterable[int]) -> "SequenceShards":
        """The same sequences, those of ``indices`` read once into one contiguous array in the
        stored dtype (their frames ``(T_i, D)`` views of it), the others still on disk: a rank
        holds its shard in memory and nothing else. ``ValueError`` as :meth:`read`."""
        idx = np.unique(np.asarray(list(indices), dtype=np.int64))
        if len(idx) and (idx[0] < 0 or idx[-1] >= len(self)):
            raise ValueError(
                f"indices: expected sequence indices in [0, {len(self)}), got {int(idx[0])}..{int(idx[-1])}"
            )
        offsets = np.concatenate([[0], np.cumsum(self.lengths[idx])])
        buffer = np.empty((int(offsets[-1]), self.dim), dtype=self.dtype)
        sources = list(self.sources)
        for k, i in enumerate(idx):
            view = buffer[offsets[k] : offsets[k + 1]]
            view[...] = self.read(int(i))
            sources[i] = view
        return SequenceShards(self.lengths, self.labels, self.dim, sources, self.dtype, self.origin, self.allow_nan)

    # ------------------------------------------------------------------ openers
    @classmethod
    def open(
        cls, path: str | os.PathLike, split: str | None = "train", mmap_required: bool = False
    ) -> "SequenceShards":
        """A sequence directory, an ``.npz`` file or a corpus directory (its ``split``), by what
        ``path`` holds."""
        p = Path(path)
        if p.is_dir() and (p / INDEX).exists():
            return cls.from_dir(p)
        if p.is_dir() and (p / "manifest.json").exists():
            return cls.from_corpus(p, split)
        if p.suffix == ".npz":
            return cls.from_npz(p, mmap_required)
        raise ValueError(
            f"path: {p} is neither a sequence directory ({INDEX}), a corpus directory (manifest.json) nor an .npz file"
        )

    @classmethod
    def from_arrays(
        cls,
        frames: Sequence[Any],
        labels: Sequence[int] | np.ndarray,
        dim: int | None = None,
        allow_nan: bool = False,
        origin: str = "sequences in memory",
    ) -> "SequenceShards":
        """Sequences in memory: ``frames[i]`` (T_i, D), numpy arrays or CPU tensors of one
        floating dtype, kept as given (a view of a larger array stays a view: nothing is copied
        until a batch is padded), ``labels[i]`` the class of sequence i. ``dim``: D (needed only
        when ``frames`` is empty)."""
        arrays = [f.detach().numpy() if hasattr(f, "detach") else np.asarray(f) for f in frames]
        if len(arrays) != len(labels):
            raise ValueError(f"labels: {len(labels)} labels for {len(arrays)} sequences")
        if not arrays and dim is None:
            raise ValueError("dim: needed when there is no sequence")
        dims = {a.shape[1] if a.ndim == 2 else None for a in arrays}
        if None in dims or len(dims) > 1 or (dim is not None and dims - {dim}):
            raise ValueError(f"frames: expected (T_i, D) arrays of one dimension D, got {sorted(map(str, dims))}")
        dtypes = {a.dtype for a in arrays}
        if len(dtypes) > 1 or not dtypes <= {np.dtype(np.float32), np.dtype(np.float64)}:
            raise ValueError(f"frames: expected float32 or float64 arrays of one dtype, got {sorted(map(str, dtypes))}")
        return cls(
            [a.shape[0] for a in arrays],
            labels,
            int(dim if dim is not None else dims.pop()),
            arrays,
            dtypes.pop() if dtypes else np.dtype(np.float64),
            origin,
            allow_nan,
        )

    @classmethod
    def from_dir(cls, path: str | os.PathLike) -> "SequenceShards":
        root = Path(path)
        ipath = root / INDEX
        check_regular_file(ipath)
        index = parse_json(ipath.read_text(encoding="utf-8"), str(ipath))
        if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
            raise ValueError(f"{ipath}: not a sequence index (format {INDEX_FORMAT!r})")
        if index.get("version") != INDEX_VERSION:
            raise ValueError(f"{ipath}: version {index.get('version')!r}, this reader knows {INDEX_VERSION}")
        seqs, dim = index.get("sequences"), index.get("dim")
        if not isinstance(seqs, list) or isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"{ipath}: expected 'sequences' (a list) and 'dim' (a positive integer)")
        lengths, labels, sources = [], [], []
        for k, e in enumerate(seqs):
            ok = isinstance(e, dict) and isinstance(e.get("file"), str)
            ok = ok and all(isinstance(e.get(f), int) and not isinstance(e.get(f), bool) for f in ("n_frames", "label"))
            if not ok:
                raise ValueError(f"{ipath}: sequences[{k}]: expected {{'file': str, 'n_frames': int, 'label': int}}")
            f = root / e["file"]
            if root.resolve() not in f.resolve().parents:
                raise ValueError(f"{ipath}: sequences[{k}]: file {e['file']!r} is outside {root}")
            lengths.append(e["n_frames"])
            labels.append(e["label"])
            sources.append(f)
        return cls(lengths, labels, dim, sources, np.dtype(index.get("dtype", "float64")), str(ipath))

    @classmethod
    def from_npz(cls, path: str | os.PathLike, mmap_required: bool = False) -> "SequenceShards":
        p = Path(path)
        x = npz_member(p, "x", mmap_required)
        lengths = np.asarray(npz_member(p, "lengths", False))
        try:
            labels = np.asarray(npz_member(p, "labels", False))
        except KeyError:
            labels = np.zeros(len(lengths), dtype=np.int64)
        if x.ndim != 3 or lengths.shape != (x.shape[0],) or labels.shape != (x.shape[0],):
            raise ValueError(
                f"{p}: expected x (B, T, D), lengths (B,), labels (B,), got {x.shape}, {lengths.shape}, {labels.shape}"
            )
        if (lengths > x.shape[1]).any():
            raise ValueError(f"{p}: a length exceeds the padded length {x.shape[1]}")
        if x.dtype not in (np.float32, np.float64):
            raise ValueError(f"{p}: x has dtype {x.dtype}, expected float32 or float64")
        return cls(lengths, labels, int(x.shape[2]), [(x, b) for b in range(x.shape[0])], x.dtype, str(p))

    @classmethod
    def from_corpus(cls, path: str | os.PathLike, split: str | None = "train") -> "SequenceShards":
        """The runs of ``split`` (None: every run), their sensor columns, from the manifest
        (which must give every run's ``n_frames``)."""
        from hmm2torch.corpora.io import read_manifest

        root = Path(path)
        manifest = read_manifest(root)
        sensors = [s["name"] for s in manifest["sensors"]]
        runs = manifest["runs"]
        if split is not None:
            ids = manifest.get("splits", {}).get(split)
            if ids is None:
                raise ValueError(f"split: {root} has no split {split!r} (has {sorted(manifest.get('splits', {}))})")
            by_id = {r["id"]: r for r in runs}
            runs = [by_id[i] for i in ids]
        missing = [r["id"] for r in runs if "n_frames" not in r]
        if missing:
            raise ValueError(f"{root}: manifest gives no n_frames for runs {missing[:5]} (needed to shard lazily)")
        sources = [(root / r["file"], tuple(sensors)) for r in runs]
        return cls([r["n_frames"] for r in runs], [0] * len(runs), len(sensors), sources, np.float64, str(root))


def npz_member(path: Path, name: str, mmap_required: bool = False) -> np.ndarray:
    """Array ``name`` of an ``.npz`` file, memory-mapped (read-only) when it is stored without
    compression; a ``KeyError`` when it is missing."""
    check_regular_file(path)
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc
    with zf:
        try:
            info = zf.getinfo(f"{name}.npy")
        except KeyError:
            raise KeyError(name) from None
        if info.compress_type != zipfile.ZIP_STORED:
            if mmap_required:
                raise ValueError(
                    f"{path}: {name} is compressed and cannot be memory-mapped (write it with numpy.savez)"
                )
            with zf.open(info) as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"{path}: {name}: bad zip local header")
        n_name, n_extra = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
        fh.seek(info.header_offset + 30 + n_name + n_extra)
        version = np.lib.format.read_magic(fh)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(fh)
        offset = fh.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: {name} holds Python objects")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


def write_sequences(
    path: str | os.PathLike,
    sequences: Iterable[tuple[np.ndarray, int]],
    dtype: np.dtype | str = np.float32,
    overwrite: bool = False,
) -> Path:
    """Write ``(frames (T, D), label)`` pairs, one at a time (the iterable may generate them),
    as a sequence directory: ``seq/<k>.npy`` and ``sequences.json``. Returns the directory."""
    root = Path(path)
    if (root / INDEX).exists() and not overwrite:
        raise ValueError(f"path: {root} already holds a sequence index (overwrite=True replaces it)")
    (root / "seq").mkdir(parents=True, exist_ok=True)
    dtype = np.dtype(dtype)
    entries, dim = [], None
    for k, (frames, label) in enumerate(sequences):
        frames = np.asarray(frames, dtype=dtype)
        if frames.ndim != 2 or frames.shape[0] < 1 or (dim is not None and frames.shape[1] != dim):
            raise ValueError(f"sequences[{k}]: expected frames (T >= 1, D = {dim}), got {frames.shape}")
        if not np.isfinite(frames).all():
            raise ValueError(f"sequences[{k}]: a frame value is not finite")
        dim = frames.shape[1]
        name = f"seq/{k:07d}.npy"
        np.save(root / name, frames)
        entries.append({"file": name, "n_frames": int(frames.shape[0]), "label": int(label)})
    if dim is None:
        raise ValueError("sequences: empty (no sequence to write)")
    index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "dim": dim, "dtype": dtype.name, "sequences": entries}
    atomic_write_text(root / INDEX, json.dumps(index))
    return root
