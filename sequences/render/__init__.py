"""Renderer: stereo images of a textured room along a real trajectory with real calibration.

`camera` (per-pixel rays through the real distortion model), `scene` (room, boxes, texture
atlas), `raycast` (vectorised ray casting + mip-mapped texture lookup), `run` (orchestration:
inputs, cache manifest, multiprocessing, ASL output).
"""
