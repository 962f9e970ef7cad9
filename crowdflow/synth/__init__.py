"""Ground truth: scenes with known motion, rendered from trajectories to a top-down video.

`render` draws the video and the true per-pixel flow and crowd mask; `truth` grids the true
motion and the people's own velocities exactly as `grid` would; `stage` is the cached `synth`
stage. The embedded `demo` scene (crowdflow/data) was simulated once with JuPedSim by
`python -m crowdflow.synth.make_demo`.
"""
