"""Every exception and warning class of btfdist, in one place.

Each is a subclass of the built-in error a caller would catch for its cause (ValueError for bad input,
OSError for files, ConnectionError for clusters), so the command line reports them as one line.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration file or variable that btfdist cannot use."""


class ClusterError(ConnectionError):
    """No cluster could be made or reached (a ConnectionError, so callers treat it as bad input)."""


class WorkerMemoryError(ValueError):
    """The workers' memory cannot hold one block (a ValueError: the memory limit given is bad input), or every
    worker stayed paused on memory for longer than ``cluster.pause-timeout``."""


class BTFFormatError(ValueError):
    """A dataset or store does not follow the raw BTF layout; the message says what to change."""


class StoreReadError(OSError):
    """A chunk of a store could not be read or decoded."""


class OutputError(ValueError):
    """An output that would be written over, inside or around one of the command's inputs."""


class LeftoverWarning(UserWarning):
    """Temporaries of an earlier, killed run were removed (or an interrupted replacement undone)."""


class WrittenDataError(OSError):
    """What a store holds after writing is not what the run computed (typically: the workers wrote to a
    file system this process does not see)."""


class CheckpointError(ValueError):
    """A checkpoint that this run may not use or leave alone (a ValueError: the CLI reports it in one line)."""


class DFMFError(ValueError):
    """A DFMF file that cannot be read: names the file, the byte offset and the cause.

    Parameters
    ----------
    path : str or path-like
        The file (kept as ``str`` in :attr:`path`).
    offset : int
        Byte offset where reading failed.
    cause : str
        What is wrong there.
    """

    def __init__(self, path, offset: int, cause: str):
        self.path = str(path)
        self.offset = int(offset)
        self.cause = cause
        super().__init__(f"{self.path}: byte {self.offset}: {cause}")


class ImageImportError(ValueError):
    """The image folder or zip cannot be imported; the message names the files and the problem."""


class TargetWarning(UserWarning):
    """A rank chosen by target that does not meet it, or a pass 1 estimate that pass 2 had to correct."""


class QueryError(ValueError):
    """A decode or render query btfdist cannot answer: a direction that is not a unit vector or lies below
    the horizon, a NaN coordinate, an out-of-range texel; the message names the first offending entry."""


class RechunkWarning(UserWarning):
    """A raw store's chunks span more texels than a block can hold once their directions are joined: the
    run rechunks them on the fly (each chunk is read more than once); the message says so and how to avoid it."""


class CheckpointWarning(UserWarning):
    """A damaged file of a checkpoint was removed before a resume (it is recomputed), or a damaged
    ``run.json`` restored."""


class SourceChangedError(ValueError):
    """The raw store changed while a run read it (rewritten between or during the passes)."""
