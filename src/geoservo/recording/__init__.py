"""Recordings of servo runs for a 3-D viewer (Rerun, extra ``[viewer]``).

:class:`~geoservo.recording.rerun_recorder.RerunRecorder` logs each camera frame of a
run (the arm posed from ``q``, the camera frustum and its depth frame, the taught
target depth, the OT correspondences, the target poses and the time series) to an
``.rrd`` file, from a background thread, off the control path. Importing this
package does not import ``rerun``.
"""

from geoservo.recording.urdf_visuals import LinkVisual, read_link_visuals

__all__ = ["LinkVisual", "read_link_visuals"]
