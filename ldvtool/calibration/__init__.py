"""Geometrical calibration of the beams (paper Sec. 3.3): from chessboard images to ``rig.yaml``.

- :mod:`~ldvtool.calibration.geometry`: pure maths: Eq. 15 (spot ray meets the board plane),
  the paper's line fit, the robust total-least-squares fit, line covariance.
- :mod:`~ldvtool.calibration.camera`: intrinsics (OpenCV model), their calibration from
  chessboard views, and the intrinsics files read (ldvtool, OpenCV FileStorage, ROS).
- :mod:`~ldvtool.calibration.board`: chessboard geometry, corner detection, planar PnP.
- :mod:`~ldvtool.calibration.spot`: the laser spot's sub-pixel centre on the board.
- :mod:`~ldvtool.calibration.dataset`: the dataset layout and the per-image work.
- :mod:`~ldvtool.calibration.pipeline`: :func:`calibrate_dataset`, the whole job.
- :mod:`~ldvtool.calibration.render`: synthetic datasets (``ldvtool simulate calibration``).
"""
