"""File formats: video reading, flow.h5, fields.nc, trajectories; names in `names`."""

# h5py and hdf5plugin's filters first: netCDF4 carries its own HDF5 library, and where it is
# loaded before them the Blosc filter's callbacks fail ("error during user callback").
import h5py  # noqa: F401, I001
import hdf5plugin  # noqa: F401
