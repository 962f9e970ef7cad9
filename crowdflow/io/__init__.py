"""File formats: video reading, flow.h5, fields.nc, trajectories; names in `names`."""
