"""Reading column blocks straight from a local Zarr v3 store's chunk files.

zarr-python decodes one chunk at a time in the calling thread into pageable NumPy memory: 0.4 GB/s (zstd) to
1.2 GB/s (uncompressed) on one thread, where the machine reads page-cached chunk files at over 40 GB/s with
16 threads and moves pinned memory to a GPU at 55 GB/s (DESIGN.md section 4). A :class:`ChunkStore` reads the
chunks of one column block itself:

- on the host, each chunk file is read (and zstd-decoded) by one of many threads straight into its place in
  the block;
- for a GPU, chunk bytes are read by many threads into pinned staging buffers, copied to the device on a
  stream of their own while the next batch is read, zstd-decoded there by nvCOMP (whole batches at once) and
  scattered into the block on the device. No pageable copy of the block is ever made.

It keeps the checked reader's guarantees: a damaged chunk (wrong size, undecodable) raises one
:class:`~btfdist.errors.StoreReadError` naming the store and the chunk, and a missing chunk is an error
("chunk missing"), never fill values. The values are bit-identical to zarr-python's (both decode the same
bytes with lossless codecs; a test checks it).

Only the layouts btfdist writes are read this way: Zarr v3 on a local file system, a regular chunk grid,
the default chunk key encoding, the ``bytes`` codec (little endian), optionally followed by ``zstd``.
:meth:`ChunkStore.open` returns None for anything else, and callers fall back to zarr-python.
"""

from __future__ import annotations

import json
import os
import struct
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..profiling import stage
from ..errors import StoreReadError

__all__ = ["ChunkStore", "default_read_threads"]

# Bytes of chunk data read per GPU batch: big enough to keep many reader threads and nvCOMP busy, small
# enough that the two pinned staging buffers stay cheap to allocate (once per worker process).
GPU_BATCH_BYTES = 1 << 30
# Uncompressed chunk files are read in pieces of this size, so every reader thread has work even when a batch
# holds fewer chunks than there are threads.
READ_PIECE_BYTES = 16 << 20
MAX_READ_THREADS = 16

_ZSTD_MAGIC = 0xFD2FB528


def default_read_threads() -> int:
    """Reader threads per block task: one per core, at most :data:`MAX_READ_THREADS`.

    Returns
    -------
    int
        ``min(MAX_READ_THREADS, os.cpu_count())``, at least 1.

    Examples
    --------
    >>> 1 <= default_read_threads() <= MAX_READ_THREADS
    True
    """
    return max(1, min(MAX_READ_THREADS, os.cpu_count() or 1))


@dataclass(frozen=True)
class ChunkRef:
    """One chunk of a block: its file and where its valid part lands in the block (m, by, bx)."""

    coords: tuple[int, ...]
    path: str
    dy: int      # offset of the chunk's first row inside the block
    dx: int      # offset of the chunk's first column inside the block
    vy: int      # valid rows (edge chunks are padded to the full chunk shape on disk)
    vx: int      # valid columns


@dataclass(frozen=True)
class ChunkStore:
    """A local Zarr v3 array of shape (view, light, channel, y, x) whose chunk files btfdist reads itself.

    Parameters
    ----------
    path : str
        The array's directory (absolute).
    shape, chunk_shape : tuple of int
        The array's shape and its regular chunk shape.
    dtype : numpy.dtype
        On-disk dtype (little endian).
    codec : {"none", "zstd"}
        The bytes-to-bytes codec after ``bytes``.
    separator : str
        Chunk key separator ("/" or ".").
    mtime : float
        Modification time of the array metadata (part of the dask token).
    """

    path: str
    shape: tuple
    chunk_shape: tuple
    dtype: np.dtype
    codec: str
    separator: str
    mtime: float

    @classmethod
    def open(cls, store, name: str = "btf") -> ChunkStore | None:
        """The array ``name`` of the store at ``store`` if its layout is one this reader handles, else None.

        Parameters
        ----------
        store : str or path-like
            A Zarr store directory.
        name : str
            The array inside it.
        """
        array_dir = Path(store).resolve() / name
        meta_file = array_dir / "zarr.json"
        try:
            meta = json.loads(meta_file.read_text())
            mtime = meta_file.stat().st_mtime
        except (OSError, ValueError):
            return None
        layout = _parse_metadata(meta)
        if layout is None:
            return None
        shape, chunk_shape, dtype, codec, separator = layout
        if len(shape) != 5 or tuple(chunk_shape[:3]) != tuple(shape[:3]):
            return None   # not whole-direction chunks: open_btf says why, zarr-python reads the rest
        return cls(str(array_dir), shape, chunk_shape, dtype, codec, separator, mtime)

    def __dask_tokenize__(self):
        return ("btfdist.ChunkStore", self.path, self.shape, self.chunk_shape, self.dtype.str, self.codec,
                self.mtime)

    @property
    def n_rows(self) -> int:
        """m = views x lights x channels."""
        return int(np.prod(self.shape[:3]))

    @property
    def chunk_nbytes(self) -> int:
        """Bytes of one decoded chunk (always the full chunk shape, also at the edges)."""
        return int(np.prod(self.chunk_shape)) * self.dtype.itemsize

    def chunk_path(self, coords) -> str:
        """File of the chunk at grid position ``coords`` (default chunk key encoding).

        Parameters
        ----------
        coords : sequence of int
            The chunk's index along each of the five axes, e.g. ``(0, 0, 0, cy, cx)``.

        Returns
        -------
        str
            ``c<sep>i<sep>j...`` below :attr:`path`; the file need not exist.
        """
        key = self.separator.join(["c", *map(str, coords)])
        return os.path.join(self.path, *key.split("/"))

    def chunk_refs(self, ys: slice, xs: slice) -> list[ChunkRef]:
        """The chunks that make up the block of texel rows ``ys`` and columns ``xs`` (chunk-aligned).

        Parameters
        ----------
        ys, xs : slice
            Texel rows and columns of the block; each starts on a chunk boundary and stops on one or at the
            array's edge.

        Returns
        -------
        list of ChunkRef
            One per chunk, row-major over the chunk grid, with where its valid part lands in the block.

        Raises
        ------
        ValueError
            If the block is not made of whole chunks.
        """
        ty, tx = self.chunk_shape[3:]
        ny, nx = self.shape[3:]
        if ys.start % ty or xs.start % tx or (ys.stop % ty and ys.stop != ny) or (xs.stop % tx and xs.stop != nx):
            raise ValueError(f"block y {ys.start}:{ys.stop}, x {xs.start}:{xs.stop} is not made of whole "
                             f"chunks of {ty} x {tx} texels")
        refs = []
        for cy in range(ys.start // ty, -(-ys.stop // ty)):
            for cx in range(xs.start // tx, -(-xs.stop // tx)):
                coords = (0, 0, 0, cy, cx)
                refs.append(ChunkRef(coords, self.chunk_path(coords), cy * ty - ys.start, cx * tx - xs.start,
                                     min(ty, ny - cy * ty), min(tx, nx - cx * tx)))
        return refs

    def read_block(self, ys: slice, xs: slice, *, device: bool = False, threads: int | None = None):
        """The block of texels ``ys`` x ``xs`` as an (m, by * bx) matrix in the store's dtype.

        Parameters
        ----------
        ys, xs : slice
            Texel rows and columns, made of whole chunks.
        device : bool
            Return a CuPy array on the current GPU (read through pinned buffers, decoded there).
        threads : int, optional
            Concurrent chunk reads; default :func:`default_read_threads`.

        Returns
        -------
        numpy.ndarray or cupy.ndarray
            Shape (m, by * bx), m = views x lights x channels, texels row-major; CuPy when ``device``.

        Raises
        ------
        StoreReadError
            If a chunk is missing, has the wrong size or cannot be decoded.
        """
        refs = self.chunk_refs(ys, xs)
        by, bx = ys.stop - ys.start, xs.stop - xs.start
        threads = threads or default_read_threads()
        if device:
            return _read_device(self, refs, by, bx, threads).reshape(self.n_rows, by * bx)
        out = np.empty((self.n_rows, by, bx), dtype=self.dtype)
        scratch = threading.local()

        def read_one(ref: ChunkRef) -> None:
            buf = getattr(scratch, "buf", None)
            if buf is None:
                buf = scratch.buf = np.empty(self.chunk_nbytes, dtype=np.uint8)
            self._decode_host(ref, buf)
            _place(out, buf, ref, self)

        with stage("read + decode (host)"):
            list(_pool(threads).map(read_one, refs))
        return out.reshape(self.n_rows, by * bx)

    # -- host side --------------------------------------------------------------------------------------

    def _read_file(self, ref: ChunkRef, into=None):
        """The bytes of a chunk file (into ``into``, a uint8 buffer, when given); errors name the chunk."""
        try:
            with open(ref.path, "rb", buffering=0) as f:
                size = os.fstat(f.fileno()).st_size
                if into is None:
                    into = np.empty(size, dtype=np.uint8)
                elif into.nbytes < size:
                    raise self._damaged(ref, f"{size} bytes on disk, more than a chunk can hold "
                                             f"({into.nbytes})")
                view = memoryview(into)[:size]
                got = 0
                while got < size:
                    n = f.readinto(view[got:])
                    if not n:
                        break
                    got += n
        except FileNotFoundError:
            raise self._missing(ref) from None
        except OSError as exc:
            raise self._damaged(ref, f"{type(exc).__name__}: {exc}") from None
        if got != size:
            raise self._damaged(ref, f"read {got} of {size} bytes")
        return into[:size]

    def _read_range(self, ref: ChunkRef, into, offset: int) -> None:
        """Read ``into.nbytes`` bytes of a chunk file from ``offset`` into ``into`` (uint8)."""
        try:
            fd = os.open(ref.path, os.O_RDONLY)
        except FileNotFoundError:
            raise self._missing(ref) from None
        except OSError as exc:
            raise self._damaged(ref, f"{type(exc).__name__}: {exc}") from None
        try:
            view, got = memoryview(into), 0
            while got < into.nbytes:
                n = os.preadv(fd, [view[got:]], offset + got)
                if not n:
                    raise self._damaged(ref, f"ends at byte {offset + got}, expected {self.chunk_nbytes}")
                got += n
        except OSError as exc:
            raise self._damaged(ref, f"{type(exc).__name__}: {exc}") from None
        finally:
            os.close(fd)

    def _decode_host(self, ref: ChunkRef, buf) -> None:
        """Decode a chunk into ``buf`` (uint8, :attr:`chunk_nbytes` long)."""
        if self.codec == "none":
            data = self._read_file(ref, buf)
            if data.nbytes != self.chunk_nbytes:
                raise self._damaged(ref, f"{data.nbytes} bytes, expected {self.chunk_nbytes}")
            return
        frame = self._read_file(ref)
        self._check_frame(ref, frame)
        import numcodecs

        try:
            numcodecs.Zstd().decode(frame, out=buf)
        except Exception as exc:  # numcodecs raises RuntimeError/ValueError for damaged frames
            raise self._damaged(ref, f"{type(exc).__name__}: {exc}") from None

    def _check_frame(self, ref: ChunkRef, frame, walk: bool = False) -> None:
        """Check a zstd frame's header (and with ``walk`` its block structure) before decoding it."""
        size = zstd_content_size(frame)
        if size is None:
            raise self._damaged(ref, "not a zstd frame with its content size")
        if size != self.chunk_nbytes:
            raise self._damaged(ref, f"decodes to {size} bytes, expected {self.chunk_nbytes}")
        if walk:
            problem = zstd_frame_problem(frame)
            if problem:
                raise self._damaged(ref, problem)

    def _where(self, ref: ChunkRef) -> str:
        rel = os.path.relpath(ref.path, os.path.dirname(self.path))
        return f"{os.path.dirname(self.path)}: chunk {rel} (texels y {ref.coords[3] * self.chunk_shape[3]}+, " \
               f"x {ref.coords[4] * self.chunk_shape[4]}+)"

    def _missing(self, ref: ChunkRef) -> StoreReadError:
        return StoreReadError(f"{self._where(ref)}: chunk missing; the store is incomplete: restore or rewrite it")

    def _damaged(self, ref: ChunkRef, cause: str) -> StoreReadError:
        return StoreReadError(f"{self._where(ref)}: cannot read ({cause}); the store is damaged: restore or "
                              "rewrite it")


def _place(out, buf, ref: ChunkRef, store: ChunkStore) -> None:
    """Copy the valid part of a decoded chunk (bytes in ``buf``) into the block ``out`` (m, by, bx)."""
    ty, tx = store.chunk_shape[3:]
    chunk = buf[: store.chunk_nbytes].view(store.dtype).reshape(store.n_rows, ty, tx)
    out[:, ref.dy:ref.dy + ref.vy, ref.dx:ref.dx + ref.vx] = chunk[:, : ref.vy, : ref.vx]


def stored_nbytes(path, name: str = "btf") -> int | None:
    """Bytes of the array ``name`` of a Zarr store, from its metadata alone (no zarr, xarray or dask import).

    What a command knows of its input before it opens it: enough to choose the local cluster's shape
    (:func:`btfdist.runtime.shape.local_shape`) while the input is opened and checked.

    Parameters
    ----------
    path : str or path-like
        A Zarr store (v3 ``zarr.json`` or v2 ``.zarray``) on the local file system.
    name : str, default "btf"
        The array.

    Returns
    -------
    int or None
        ``prod(shape) * itemsize``; None where the metadata cannot be read (the check that follows says why).
    """
    folder = Path(path).expanduser() / name
    for meta_name, dtype_key in (("zarr.json", "data_type"), (".zarray", "dtype")):
        try:
            meta = json.loads((folder / meta_name).read_text())
            shape = [int(n) for n in meta["shape"]]
            itemsize = np.dtype(meta[dtype_key]).itemsize
        except (OSError, ValueError, KeyError, TypeError):
            continue
        return int(np.prod(shape, dtype=np.int64)) * itemsize
    return None


def _parse_metadata(meta: dict):
    """(shape, chunk_shape, dtype, codec, separator) of a Zarr v3 array btfdist reads itself, else None."""
    if meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
        return None
    if meta.get("storage_transformers"):
        return None
    grid = meta.get("chunk_grid", {})
    encoding = meta.get("chunk_key_encoding", {})
    if grid.get("name") != "regular" or encoding.get("name") != "default":
        return None
    separator = encoding.get("configuration", {}).get("separator", "/")
    try:
        dtype = np.dtype(meta["data_type"]).newbyteorder("<")
    except (KeyError, TypeError):
        return None
    if dtype.kind != "f":
        return None
    codecs = meta.get("codecs", [])
    if not codecs or codecs[0].get("name") != "bytes":
        return None
    if codecs[0].get("configuration", {}).get("endian", "little") != "little" and dtype.itemsize > 1:
        return None
    rest = [c.get("name") for c in codecs[1:]]
    if rest == []:
        codec = "none"
    elif rest == ["zstd"]:
        codec = "zstd"
    else:
        return None
    return (tuple(meta["shape"]), tuple(grid["configuration"]["chunk_shape"]), dtype, codec, separator)


def zstd_content_size(frame) -> int | None:
    """Decoded size written in a zstd frame header, or None (not a frame, or no size in it).

    >>> import numcodecs
    >>> zstd_content_size(numcodecs.Zstd().encode(bytes(1000)))
    1000
    """
    head = bytes(frame[:18])
    if len(head) < 5 or struct.unpack_from("<I", head)[0] != _ZSTD_MAGIC:
        return None
    descriptor = head[4]
    fcs_flag, single_segment, dict_flag = descriptor >> 6, (descriptor >> 5) & 1, descriptor & 3
    pos = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag]
    size = (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    if size == 0 or len(head) < pos + size:
        return None
    value = int.from_bytes(head[pos:pos + size], "little")
    return value + 256 if size == 2 else value


ZSTD_MAX_BLOCK = 128 << 10


def zstd_frame_problem(frame) -> str | None:
    """Why ``frame`` (one zstd frame, nothing after it) is malformed, or None.

    Walks the block headers (RFC 8878, section 3.1.1.2) without decoding: a truncated, padded or garbled frame
    is found here, before a GPU decoder reads past the end of its buffer.

    >>> import numcodecs
    >>> frame = numcodecs.Zstd().encode(bytes(range(256)) * 4096)
    >>> zstd_frame_problem(frame) is None, zstd_frame_problem(frame[:-3]) is not None
    (True, True)
    """
    data = memoryview(frame).cast("B")
    if len(data) < 6 or struct.unpack_from("<I", data)[0] != _ZSTD_MAGIC:
        return "not a zstd frame"
    descriptor = data[4]
    if descriptor & 0x08:
        return "reserved bit set in the frame header"
    fcs_flag, single_segment, checksum, dict_flag = descriptor >> 6, (descriptor >> 5) & 1, (descriptor >> 2) & 1, \
        descriptor & 3
    pos = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag] + (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    end = len(data)
    while True:
        if pos + 3 > end:
            return f"frame truncated at byte {end} (inside a block header)"
        header = data[pos] | (data[pos + 1] << 8) | (data[pos + 2] << 16)
        last, kind, size = header & 1, (header >> 1) & 3, header >> 3
        if kind == 3:
            return f"reserved block type at byte {pos}"
        if size > ZSTD_MAX_BLOCK:
            return f"block of {size} bytes at byte {pos}, more than zstd allows"
        pos += 3 + (1 if kind == 1 else size)
        if pos > end:
            return f"frame truncated at byte {end} (a block runs to byte {pos})"
        if last:
            break
    pos += 4 if checksum else 0
    if pos != end:
        return f"frame is {pos} bytes but the chunk holds {end}"
    return None


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(threads: int) -> ThreadPoolExecutor:
    """A process-wide reader pool of ``threads`` threads (reads release the GIL; so does zstd decoding)."""
    with _POOLS_LOCK:
        if threads not in _POOLS:
            _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="btfdist-read")
        return _POOLS[threads]


# -- device side ----------------------------------------------------------------------------------------


class _Staging(threading.local):
    """Per task thread: a CUDA stream for copies and decoding, two pinned buffers, the nvCOMP codec."""

    def __init__(self):
        import cupy

        # The codec first: when the thread ends, its attributes are released in this order, and an nvCOMP
        # codec released after the stream it decodes on crashes the process (nvidia-nvcomp-cu13 6.0: SIGSEGV
        # at the exit of a thread that decoded, seen on an H200 with CuPy 14.2).
        self.codec = None
        self.stream = cupy.cuda.Stream(non_blocking=True)
        self.pinned = [None, None]

    def buffer(self, slot: int, nbytes: int):
        import cupyx

        buf = self.pinned[slot]
        if buf is None or buf.nbytes < nbytes:
            buf = self.pinned[slot] = cupyx.empty_pinned(nbytes, dtype=np.uint8)
        return buf

    def zstd(self):
        if self.codec is None:
            import cupy
            from nvidia import nvcomp

            self.codec = nvcomp.Codec(algorithm="Zstd", bitstream_kind=nvcomp.BitstreamKind.RAW,
                                      device_id=cupy.cuda.Device().id, cuda_stream=self.stream.ptr)
        return self.codec


_STAGING: _Staging | None = None
_STAGING_LOCK = threading.Lock()


def _staging() -> _Staging:
    """This thread's staging (a thread-local object: created once per process, initialized per thread)."""
    global _STAGING
    with _STAGING_LOCK:
        if _STAGING is None:
            _STAGING = _Staging()
    return _STAGING


def _batches(refs, sizes, limit: int):
    batch, total = [], 0
    for ref, size in zip(refs, sizes):
        if batch and total + size > limit:
            yield batch
            batch, total = [], 0
        batch.append((ref, size))
        total += size
    if batch:
        yield batch


def _file_size(store: ChunkStore, ref: ChunkRef) -> int:
    try:
        return os.stat(ref.path).st_size
    except FileNotFoundError:
        raise store._missing(ref) from None
    except OSError as exc:
        raise store._damaged(ref, f"{type(exc).__name__}: {exc}") from None


def _read_device(store: ChunkStore, refs, by: int, bx: int, threads: int):
    """Pinned staging, host-to-device copies and nvCOMP decoding, double-buffered per batch of chunks."""
    import cupy

    staging = _staging()
    stream = staging.stream
    sizes = [_file_size(store, ref) for ref in refs]
    if store.codec == "none":
        for ref, size in zip(refs, sizes):
            if size != store.chunk_nbytes:
                raise store._damaged(ref, f"{size} bytes, expected {store.chunk_nbytes}")
    out = cupy.empty((store.n_rows, by, bx), dtype=store.dtype)
    pool = _pool(threads)
    ty, tx = store.chunk_shape[3:]
    events = [None, None]
    keep = [None, None]   # device buffers of a batch in flight stay referenced until its event has passed
    for b, batch in enumerate(_batches(refs, sizes, GPU_BATCH_BYTES)):
        slot = b % 2
        if events[slot] is not None:
            events[slot].synchronize()   # the copy that last used this pinned buffer has finished
        offsets = np.cumsum([0] + [size for _, size in batch])
        pinned = staging.buffer(slot, int(offsets[-1]))

        def read_one(job, batch=batch, offsets=offsets, pinned=pinned):
            i, start, stop = job
            ref, size = batch[i]
            base = int(offsets[i])
            if store.codec == "none":
                store._read_range(ref, pinned[base + start:base + stop], start)
            else:
                frame = store._read_file(ref, pinned[base:base + size])
                store._check_frame(ref, frame, walk=True)   # nvCOMP must never see a malformed frame

        piece = READ_PIECE_BYTES if store.codec == "none" else None
        jobs = [(i, a, min(size, a + piece)) for i, (_, size) in enumerate(batch) for a in range(0, size, piece)] \
            if piece else [(i, 0, size) for i, (_, size) in enumerate(batch)]
        with stage("read files (pinned)"):
            list(pool.map(read_one, jobs))
        with stream:
            raw = cupy.empty(int(offsets[-1]), dtype=np.uint8)
            with stage("host to device", device=True):
                raw.set(pinned[: int(offsets[-1])], stream=stream)
            parts = [raw[offsets[i]:offsets[i + 1]] for i in range(len(batch))]
            if store.codec == "zstd":
                with stage("decode (nvCOMP)", device=True):
                    parts = _nvcomp_decode(staging, store, batch, parts)
            with stage("scatter into block (GPU)", device=True):
                for (ref, _), part in zip(batch, parts):
                    chunk = part.view(store.dtype).reshape(store.n_rows, ty, tx)
                    out[:, ref.dy:ref.dy + ref.vy, ref.dx:ref.dx + ref.vx] = chunk[:, : ref.vy, : ref.vx]
            keep[slot] = (raw, parts)
            events[slot] = stream.record()
    stream.synchronize()
    return out


def _nvcomp_decode(staging: _Staging, store: ChunkStore, batch, parts):
    import cupy
    from nvidia import nvcomp

    try:
        decoded = staging.zstd().decode(nvcomp.as_arrays(parts))
    except Exception as exc:  # nvCOMP reports damaged frames as exceptions of its own
        raise StoreReadError(f"{os.path.dirname(store.path)}: cannot decode a batch of {len(batch)} chunks "
                             f"({batch[0][0].path} ...) on the GPU ({type(exc).__name__}: {exc}); the store is "
                             "damaged: restore or rewrite it") from None
    out = []
    for (ref, _), array in zip(batch, decoded):
        part = cupy.asarray(array).view(np.uint8).ravel()
        if part.nbytes != store.chunk_nbytes:
            raise store._damaged(ref, f"decodes to {part.nbytes} bytes on the GPU, expected {store.chunk_nbytes}")
        out.append(part)
    return out
