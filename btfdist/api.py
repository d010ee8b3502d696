"""The front door: :func:`compress` and :func:`evaluate` resolve the options, pick the method, open the inputs,
use a client and run. Everything they do is delegated: options to :mod:`btfdist.options`, methods to
:mod:`btfdist.methods`, opening and checking to :mod:`btfdist.pipeline.inputs`, clusters to
:mod:`btfdist.runtime.client`.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import xarray as xr

from . import methods
from .config import OPTIONS, resolve
from .io.stores import open_btf
from .options import CompressOptions, resolve_compress
from .pipeline.evaluate import open_evaluate_inputs
from .pipeline.inputs import Inputs, open_inputs
from .runtime.client import use_client

__all__ = ["Plan", "check_compress_inputs", "check_evaluate_inputs", "compress", "decode", "evaluate", "open_btf"]

#: The ``compress`` options :func:`compress` takes as keyword arguments (every key of the section).
COMPRESS_KEYWORDS = tuple(key.replace("-", "_") for key in OPTIONS["compress"])


@dataclass(frozen=True)
class Plan:
    """A compress run opened and checked, ready to run: what :func:`check_compress_inputs` returns.

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
        The raw BTF and the output.
    options : btfdist.options.CompressOptions
        Every option, resolved and checked against the matrix.
    method : btfdist.methods.Method
        What runs.
    cluster : dict
        The resolved ``cluster`` options (for a cluster to start, and ``pause-timeout``).
    """

    inputs: Inputs
    options: CompressOptions
    method: methods.Method
    cluster: dict

    @property
    def data_bytes(self) -> int:
        """Bytes of raw data one pass reads (the cropped cube in the store's dtype)."""
        return int(self.inputs.cube.nbytes)

    def run(self, client, *, progress: bool = False) -> xr.Dataset:
        """Run the method on ``client``.

        Parameters
        ----------
        client : distributed.Client
        progress : bool, default False

        Returns
        -------
        xarray.Dataset
        """
        import dask

        # The GPU workers' setup is read at call time by the pipeline (btfdist.runtime.gpu.prepare_workers).
        gpu = {f"btfdist.cluster.{key}": self.cluster[key] for key in ("gpu-warmup", "gpu-memory-limit")}
        with dask.config.set(gpu):
            return self.method.run(self.inputs, self.options, client, progress=progress,
                                   pause_timeout=self.cluster["pause-timeout"])


def check_compress_inputs(source, out=None, *, config_file=None, cluster=None, **options) -> Plan:
    """Resolve the options and open and check everything :func:`compress` reads and writes, before any
    cluster work (the CLI calls it before it starts a cluster, so a bad input is a one-line error).

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        As in :func:`compress`.
    out : path, optional
        As in :func:`compress`.
    config_file : path, optional
        As in :func:`compress`.
    cluster : dict, optional
        As in :func:`compress`.
    **options
        As in :func:`compress`.

    Returns
    -------
    Plan

    Raises
    ------
    ConfigError, ValueError, FileNotFoundError, BTFFormatError, OutputError, FileExistsError
        As :func:`compress`, before any work.
    """
    registered = methods.registered()
    resolved = resolve_compress(options, config_file=config_file, methods=registered, has_output=out is not None)
    inputs, resolved = open_inputs(source, out, resolved)
    return Plan(inputs, resolved, registered[resolved.method], resolve("cluster", cluster, config_file=config_file))


def compress(source, out=None, *, client=None, cluster: dict | None = None, progress: bool = False,
             config_file=None, **options) -> xr.Dataset:
    """Compress a raw BTF: ``btf ~ mean + U diag(S) V^T`` by the block method on a Dask cluster.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        The raw BTF (see :func:`btfdist.open_btf`). A path is made absolute first, so workers in another
        working directory read the same store.
    out : path, optional
        Zarr store to write the compressed BTF to, atomically (a temporary sibling renamed into place);
        before the rename V is read back in this process and checked against pass 2. Without ``out`` the
        result is computed into memory.
    client : distributed.Client, optional
        Cluster to run on; default the current client, else a new one from the ``cluster`` options.
    cluster : dict, optional
        Options of the ``cluster`` section for a new cluster (and ``pause-timeout`` for any).
    progress : bool, default False
        Draw progress bars on stderr.
    config_file : path, optional
        YAML file of options (sections ``compress`` and ``cluster``).
    **options
        Every key of the ``compress`` section of :data:`btfdist.config.OPTIONS`; None takes the configured
        value. (Replaced below by one entry per key, from the table.)

    Returns
    -------
    xarray.Dataset
        The compressed BTF of the method's kind (for "pca": ``U[view, light, channel, component]``,
        ``S[component]``, ``V[y, x, component]``, ``mean[view, light, channel]``), with attrs recording every
        parameter, the versions, timings per pass, bytes read and the error report (with every prefix's
        ABRDF RMSE, relative Frobenius error and captured energy). Lazily opened from ``out`` when given.

    Raises
    ------
    ConfigError
        An option outside its range (:data:`btfdist.config.OPTIONS`), in whichever layer it is.
    ValueError
        Options that do not go together, or that the data cannot take (k larger than the matrix allows).
    WorkerMemoryError
        A block does not fit a worker's memory limit (checked before any task runs), or every worker stayed
        paused on memory for ``cluster.pause-timeout`` seconds.
    WrittenDataError
        V read back from the output does not match pass 2 (the output is not committed).
    RuntimeError
        Called while a spawned worker process imports the main script (no ``if __name__ == "__main__":``
        guard around the call).

    Examples
    --------
    Dask starts worker processes that import the main script again, so a script guards the call:

    >>> if __name__ == "__main__":                                    # doctest: +SKIP
    ...     ds = btfdist.compress("raw.zarr", "out.zarr", k=120)
    """
    plan = check_compress_inputs(source, out, config_file=config_file, cluster=cluster, **options)
    with use_client(client, plan.cluster, plan.data_bytes) as cl:
        return plan.run(cl, progress=progress)


def _options_doc(section: str) -> str:
    """The numpydoc entries of a section's keys, from the table: type, help and default."""
    import textwrap

    entries = []
    for key, spec in OPTIONS[section].items():
        if spec.choices:
            kind = "{" + ", ".join(repr(c) for c in spec.choices) + "}"
        else:
            kind = {"selection": "str, slice or sequence of int", "size": "str or int"}.get(spec.kind) or \
                spec.kind.__name__
        text = f"{spec.help} Default: {spec.default!r}."
        entries.append(f"    {key.replace('-', '_')} : {kind}, optional\n" +
                       textwrap.indent(textwrap.fill(text, 108), " " * 8) + "\n")
    return "".join(entries)


# The keyword arguments are the options table's keys: state them in the signature and the docstring.
compress.__doc__ = compress.__doc__.replace(
    """    **options
        Every key of the ``compress`` section of :data:`btfdist.config.OPTIONS`; None takes the configured
        value. (Replaced below by one entry per key, from the table.)
""", _options_doc("compress"))
compress.__signature__ = inspect.signature(compress).replace(parameters=[
    *(p for p in inspect.signature(compress).parameters.values() if p.kind != inspect.Parameter.VAR_KEYWORD),
    *(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None) for name in COMPRESS_KEYWORDS)])


def check_evaluate_inputs(raw, compressed) -> tuple[xr.Dataset, xr.Dataset]:
    """Open and check a raw / compressed pair (shapes must agree) before any cluster work.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A compressed BTF of any registered kind.

    Returns
    -------
    raw : xarray.Dataset
        Cropped as the compressed BTF was made.
    compressed : xarray.Dataset

    Raises
    ------
    FileNotFoundError, BTFFormatError
        A missing input, one that is not a raw or compressed BTF, or a pair whose shapes do not match.
    """
    return open_evaluate_inputs(raw, compressed)


def evaluate(raw, compressed, *, client=None, cluster: dict | None = None, block_cols: int | None = None,
             reader: str | None = None, progress: bool = False, plots=None) -> dict:
    """Error report of a compressed BTF against its raw data, computed out-of-core block by block.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A ``btfdist compress`` output of any method.
    client : distributed.Client, optional
        As in :func:`compress`.
    cluster : dict, optional
        As in :func:`compress`.
    block_cols : int, optional
        Texels per block; default from the workers' memory, at least one block per worker thread where the
        chunks allow it.
    reader : {"auto", "zarr"}, optional
        How blocks are read from the raw store (as ``compress``'s option).
    progress : bool, default False
        Draw a progress bar on stderr.
    plots : path, optional
        A folder for the figures of :func:`btfdist.viz.plots.write_evaluation_plots` (spectrum, error against
        rank, per-texel and per-direction error); the report then also holds every prefix's error
        (``abrdf_rmse_prefix``) and ``plots``.

    Returns
    -------
    dict
        ``abrdf_rmse`` (the seed paper's eq. 7), ``relative_frobenius_error``, ``psnr_db`` (peak = ``max |raw|``;
        None for an exact reconstruction), ``captured_energy``, the sizes, ``n_blocks`` and ``seconds``.
        Every value is JSON (``allow_nan=False``).
    """
    from .pipeline.evaluate import prepare_evaluate

    job = prepare_evaluate(raw, compressed, reader=reader, plots=plots, methods=methods.registered())
    cluster_opts = resolve("cluster", cluster)
    with use_client(client, cluster_opts) as cl:
        return job.run(cl, block_cols=block_cols, progress=progress, pause_timeout=cluster_opts["pause-timeout"])


def decode(source, uv, light_dirs, view_dirs, *, address: str = "wrap", horizon: str = "error", rank=None,
           dtype="float32", strategy: str = "auto"):
    """Decode a compressed (or raw) BTF at texture points and directions, with interpolation.

    Spatially bilinear over 4 texels (the texture wraps), angularly barycentric over 3 sampled views and 3
    sampled lights on a Delaunay triangulation of each direction set in parabolic coordinates
    (:mod:`btfdist.model.mesh`): 36 products of the factors per query. Only the chunks of V that hold the
    texels asked for are read; nothing the size of the BTF is built.

    Parameters
    ----------
    source : str, path-like, xarray.Dataset or btfdist.model.sampling.Sampler
        A compressed store of any kind (pca, localpca, per-channel), a raw BTF store, a Dataset of either,
        or a sampler of one (:func:`btfdist.model.sampling.sampler_for`: keeps what it read between calls).
    uv : array-like of shape (..., 2)
        Texture coordinates (u along x, v along y); texel (y, x) has its centre at ``((x + 0.5) / nx,
        (y + 0.5) / ny)``. A CuPy array decodes on its GPU.
    light_dirs, view_dirs : array-like of shape (..., 3)
        Unit vectors in the surface frame (z the normal, x along the texture's x axis), broadcast against
        ``uv``.
    address : {"wrap", "clamp"}, default "wrap"
        Outside [0, 1): tiled, or clamped to the edge.
    horizon : {"error", "clamp"}, default "error"
        A direction below the horizon: an error, or moved onto it.
    rank : int, optional
        Decode with the first ``rank`` components.
    dtype : str or numpy dtype, default "float32"
        Of the products and the result.
    strategy : {"auto", "grouped", "gather"}
        See :meth:`btfdist.model.sampling.Sampler.evaluate`.

    Returns
    -------
    array of shape ``(..., n_channel)``
        Linear radiance, NumPy or CuPy as ``uv``.

    Raises
    ------
    QueryError
        A NaN coordinate, a non-unit or below-horizon direction (one line naming the first).
    FileNotFoundError, BTFFormatError
        A path that is no BTF store.

    See Also
    --------
    btfdist.model.decode.decode : the stored values on index selections, without interpolation.

    Examples
    --------
    >>> import numpy as np
    >>> from btfdist.model.directions import UBO2003
    >>> from btfdist.model.layout import make_dataset
    >>> ds = make_dataset(np.full((81, 81, 1, 2, 2), 0.5, np.float32), UBO2003.theta, UBO2003.phi,
    ...                   UBO2003.theta, UBO2003.phi, ["Y"])
    >>> decode(ds, [[0.1, 0.2], [0.7, 0.9]], [0.0, 0.0, 1.0], [0.6, 0.0, 0.8]).tolist()
    [[0.5], [0.5]]
    """
    import os

    import numpy as np

    from .io.compressed import open_any
    from .model.sampling import decode_at

    if isinstance(source, (str, os.PathLike)):
        source = open_any(source)
    return decode_at(source, uv, light_dirs, view_dirs, address=address, horizon=horizon, rank=rank,
                     dtype=np.dtype(dtype), strategy=strategy)
