"""Optical flow: video reading, flow backends, crowd masks and the `extract` stage."""
