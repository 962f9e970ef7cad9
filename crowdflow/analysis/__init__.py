"""Analysis maps of crowd velocity fields: curl, divergence, speed, density, crowd pressure, stress.

One module per quantity (pure numpy functions on [..., ny, nx] arrays), `render` for colour maps
and video, `summary` for where and when each quantity peaks, `stage` for the cached `analyze`
stage that writes `analysis.nc`.
"""
