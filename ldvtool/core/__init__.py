"""Pure maths: the measurement model, the solver, conditions and conditioning.

Nothing in this package reads or writes files or prints. Units: millimetres, seconds,
mm/s, rad/s. Frames: the calibration frame (the calibration camera's, OpenCV convention).
"""
