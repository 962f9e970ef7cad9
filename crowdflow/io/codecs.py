"""How flow.h5's chunks are compressed: gzip (portable), Blosc / LZ4 through hdf5plugin (fast), or none.

Every codec stores the same float16 values (FLOW_QUANTUM-rounded flow); only the bytes on disk
and who can read them differ, so the codec is kept in the extract cache key (a user who asks
for the portable gzip file must not be handed a Blosc one) and in flow.h5's `codec` attribute.

- `gzip`: shuffle + deflate (level 1, RLE), HDF5's built-in filters: any HDF5 reader.
- `blosc-lz4` (default): Blosc (filter 32001), byte shuffle + LZ4; `blosc-zstd`: the same with
  Zstd level 1 (smaller than gzip, still faster). `lz4`: the bare LZ4 filter (32004).
  Readers need the filter: in Python `import hdf5plugin` before h5py opens the file; `h5dump`
  and other HDF5 tools with `HDF5_PLUGIN_PATH=$(python -c "import hdf5plugin; print(hdf5plugin.PLUGIN_PATH)")`.
- `none`: raw chunks, any HDF5 reader, 3-4x the size of gzip.

Measured with `crowdflow bench extract` (rows `extract-overhead`, vtest.avi 768 x 576, DIS fast, CPU of
all threads per pair): the stage with none 16.2 ms, Blosc-LZ4 18.0 ms, gzip 25.3 ms, bare OpenCV 11.7 ms.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import hdf5plugin  # noqa: F401  (registers the Blosc / LZ4 filters with h5py)
import numpy as np

from crowdflow.errors import BadInput

GZIP_LEVEL = 1
DEFAULT_CODEC = "blosc-lz4"


def _shuffle(a: np.ndarray) -> bytes:
    """HDF5's shuffle filter: byte k of every element, for k = 0..itemsize-1, in turn."""
    b = np.ascontiguousarray(a).view(np.uint8).reshape(-1, a.dtype.itemsize)
    return b.T.tobytes()


def _gzip(a: np.ndarray) -> bytes:
    """Shuffle + deflate, exactly what HDF5's shuffle and gzip filters decode (zlib releases the GIL)."""
    c = zlib.compressobj(GZIP_LEVEL, zlib.DEFLATED, 15, 8, zlib.Z_RLE)
    return c.compress(_shuffle(a)) + c.flush()


def _raw(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@dataclass(frozen=True)
class Codec:
    """One way of storing chunks.

    Attributes:
        name: the `--codec` word.
        plugin: needs hdf5plugin's filter to be read (h5py: `import hdf5plugin`; tools: HDF5_PLUGIN_PATH).
        expected_ratio: raw float16 bytes / stored bytes to plan disk space with, below the
            ratios measured on vtest.avi's DIS flow (gzip 4.1, blosc-zstd 4.5, blosc-lz4 2.9, lz4 2.5).
    """

    name: str
    plugin: bool
    expected_ratio: float

    def dataset_options(self) -> dict[str, Any]:
        """Keyword arguments of h5py's create_dataset for this codec."""
        if self.name == "gzip":
            return {"compression": "gzip", "compression_opts": GZIP_LEVEL, "shuffle": True}
        if self.name == "blosc-lz4":
            return dict(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE))
        if self.name == "blosc-zstd":
            return dict(hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE))
        if self.name == "lz4":
            return dict(hdf5plugin.LZ4())
        return {}

    def write(self, dataset, index: int, chunk: np.ndarray) -> None:
        """Store one chunk (a whole [1, ...] slab at `index` of axis 0) of a dataset made with dataset_options.

        gzip and none are encoded here and written with write_direct_chunk; plugin codecs go
        through HDF5's filter pipeline.
        """
        offset = (index,) + (0,) * (dataset.ndim - 1)
        if self.name == "gzip":
            dataset.id.write_direct_chunk(offset, _gzip(chunk))
        elif self.name == "none":
            dataset.id.write_direct_chunk(offset, _raw(chunk))
        else:
            dataset[index] = chunk


CODECS: dict[str, Codec] = {c.name: c for c in (Codec("blosc-lz4", True, 2.0), Codec("blosc-zstd", True, 3.0),
                                                  Codec("lz4", True, 2.0), Codec("gzip", False, 3.0),
                                                  Codec("none", False, 1.0))}


def get_codec(name: str) -> Codec:
    """The codec of a `--codec` word; an unknown one is a BadInput listing the valid ones."""
    if name not in CODECS:
        raise BadInput(f"unknown codec '{name}'", f"choose one of {', '.join(CODECS)}")
    return CODECS[name]


def plugin_path() -> str:
    """The folder of hdf5plugin's filters, for HDF5_PLUGIN_PATH of h5dump and other HDF5 tools."""
    return str(hdf5plugin.PLUGIN_PATH)
