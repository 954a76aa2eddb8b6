"""Per-camera robot detector learned on site (paper Sec. 3.1): labelled spins, random walks,
a position detector and an orientation estimator.

Pure logic (numpy/torch), no transport. Modules:

- :mod:`relay.detector.labels`: spin label files, box interpolation, heading from motion.
- :mod:`relay.detector.model`: the networks, checkpoints and the :class:`Detector`.
- :mod:`relay.detector.collect`: data collection against the simulator ``World``.
- :mod:`relay.detector.train`: training loops.

Conventions: pixels u right, v down, full camera resolution, pixel centres at integers;
boxes (x0, y0, x1, y1) in continuous pixel coordinates; image heading atan2(dv, du) in
radians (0 = image right, pi/2 = image down).
"""

from relay.detector.labels import LabelError
from relay.detector.model import Detector, DetectorError, DetectorOutput

__all__ = ["Detector", "DetectorError", "DetectorOutput", "LabelError"]
