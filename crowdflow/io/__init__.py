"""File formats: video reading, flow.h5, fields.nc, trajectories; names in `names`."""

# h5py and hdf5plugin's filters first: netCDF4 carries its own HDF5 library, and where it is
# loaded before them the Blosc filter's callbacks fail ("error during user callback"). The same
# failure follows where HDF5_PLUGIN_PATH names hdf5plugin's folder (as the README tells for
# h5dump): HDF5 would then load the filters itself, unbound to h5py's library, so that folder is
# dropped from this process's plugin path and hdf5plugin registers them.
import os as _os

import h5py as _h5py  # noqa: I001
from h5py import h5pl as _h5pl

import hdf5plugin as _hdf5plugin

_ours = _os.path.realpath(str(_hdf5plugin.PLUGIN_PATH))
for _i in reversed(range(_h5pl.size())):
    if _os.path.realpath(_h5pl.get(_i).decode()) == _ours:
        _h5pl.remove(_i)
_hdf5plugin.register(force=True)
