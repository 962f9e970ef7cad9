"""Every name used in crowdflow's files: netCDF variables, dimensions, attributes, HDF5 datasets.

Import these constants instead of writing the strings, so that a rename is one edit.
"""

# --- fields.nc (xarray / netCDF4, CF-1.12 style) -------------------------------------------
DIM_TIME = "time"
DIM_Y = "y"
DIM_X = "x"
DIM_TRIAL = "trial"

COORD_FRAME = "frame"  # frame index beside time, dims (time,)

VAR_U = "u"  # velocity, x component (px s-1 or m s-1)
VAR_V = "v"  # velocity, y component
VAR_MASS = "mass"  # P2G weight sum of the gridded pixels / particles
VAR_OCCUPANCY = "occupancy"  # fraction of crowd pixels per cell
VAR_BODY = "body"  # fraction of the cell the persons' bodies cover (the mask's body silhouettes)
VAR_DENSITY = "density"  # persons m-2
VAR_U_PEOPLE = "u_people"  # P2G of the people's own velocities (ground truth)
VAR_V_PEOPLE = "v_people"
VAR_MASS_PEOPLE = "mass_people"
VAR_U_STD = "u_std"  # spread over stochastic trials
VAR_V_STD = "v_std"

ATTR_DX = "dx"
ATTR_FPS = "fps"
ATTR_UNITS = "units"
ATTR_SPACE_UNITS = "space_units"
ATTR_SOURCE = "source"
ATTR_SOURCE_SHA = "source_sha"  # fields.nc of a video: the video's content hash (its flow.h5's), for analyze --over
ATTR_TITLE = "title"  # CF global attribute: what the file holds (a simulated scene as edited)
ATTR_MASK = "mask"
ATTR_PX_PER_M = "px_per_m"
ATTR_ORIGIN = "origin"  # (x0, y0) of the gridded region, in space units
ATTR_WORLD_TO_PX = "world_to_px"  # (a, b, d, e, xoff, yoff): metres (y up) -> px of the video (io.geometry)
ATTR_IMAGE_TO_GROUND = "image_to_ground"  # 9 numbers, row-major: px of the video -> ground m (io.calibration)
ATTR_CALIBRATION = "calibration"  # how the ground transform was found (scale, points and their rms error)
ATTR_GEOMETRY_WKT = "geometry_wkt"  # the rendered scene's geometry, WKT lines in metres (truth.nc)
ATTR_Y_AXIS = "y_axis"  # "up" or "down": which way the grid's y points, where its producer knows (simulate: up)
ATTR_CONVENTIONS = "Conventions"
CONVENTIONS = "CF-1.12"
ATTR_VERSION = "crowdflow_version"
ATTR_PARAMS = "crowdflow_params"  # canonical JSON of the stage parameters

# --- flow.h5 (h5py) -------------------------------------------------------------------------
H5_FLOW = "flow"  # [n_pairs, H, W, 2] float16, px per frame
H5_TIME = "time"  # [n_pairs] s, time of the first frame of each pair
H5_FRAME = "frame"  # [n_pairs] index of the first frame of each pair
H5_DT = "dt"  # [n_pairs] s per frame over the pair (handles variable frame rate)
H5_MASK = "mask"  # [n_pairs, H, W] uint8, bit 0 (1) where crowd, bit 1 (2) where a body shows (optional)
H5_ATTR_FPS = "fps"
H5_ATTR_UNITS = "units"
H5_ATTR_METHOD = "method"
H5_ATTR_PARAMS = "params"
H5_ATTR_SOURCE_SHA = "source_sha"
H5_ATTR_SOURCE_NAME = "source_name"
H5_ATTR_VERSION = "crowdflow_version"
H5_ATTR_MASK_METHOD = "mask_method"
H5_ATTR_MASK_BODY = "mask_body"  # 1: the mask's bit 1 marks the bodies (crowdflow.flow.mask.body_silhouette)
H5_ATTR_CODEC = "codec"  # how the chunks are compressed (crowdflow.io.codecs)
H5_ATTR_WORLD_TO_PX = ATTR_WORLD_TO_PX  # the video's world-to-pixel transform, carried to fields.nc

# --- beside a video ---------------------------------------------------------------------------
WORLD_TO_PX_SUFFIX = ".world_to_px.json"  # video.mp4 -> video.world_to_px.json: {"world_to_px": [6 numbers]}
FLOW_UNITS = "px frame-1"

# --- analysis.nc (crowdflow analyze) and simulation outputs --------------------------------
VAR_DIVERGENCE = "divergence"  # s-1
VAR_CURL = "curl"  # s-1, dv/dx - du/dy (x right, y down)
VAR_SPEED = "speed"  # velocity units
VAR_VELOCITY_VARIANCE = "velocity_variance"  # m2 s-2, local (Gaussian) variance of velocity
VAR_PRESSURE = "pressure"  # s-2, crowd pressure (density x velocity variance)
VAR_STRESS = "stress"  # crowd-material stress magnitude on the grid
ATTR_SIGNED = "signed"  # 1 where a variable is signed (diverging colour map centred on zero)
ATTR_THRESHOLD = "danger_threshold"  # the level above which a variable is outlined as dangerous
ATTR_POSITIVE = "positive_sense"  # what a positive value of a signed variable means on the map, e.g. the curl's turn
ATTR_QUANTITY = "quantity"  # which quantity an analysis.nc holds

# --- prediction.nc (added by the learning issue) --------------------------------------------
VAR_U_TRIAL = "u_trial"  # per-trial x velocity, dims (trial, time, y, x)
VAR_V_TRIAL = "v_trial"
VAR_MASS_TRIAL = "mass_trial"
ATTR_START_TIME = "start_time"  # s, time of the observed frame the rollout starts from
ATTR_START_FRAME = "start_frame"
ATTR_MODEL = "model"  # the variant name
ATTR_SCENE = "scene"  # prediction.nc: the scene rolled out in (its name, `none`, or the one trained in)
ATTR_PARTICLE_RADIUS = "particle_radius"  # a forecast's person radius r_p (space units): its mass / (pi r_p^2) counts persons
