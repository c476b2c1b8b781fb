"""Plane geometry shared by the data layer and the simulator (no dependency on either).

- :mod:`.boxes` — oriented boxes: ``box_corners``, the exact overlap test ``obb_overlap``;
- :mod:`.frames` — the one frame transform (``to_frame``/``from_frame``, ``rotate``) and the one
  angle wrap (``wrap_angle``);
- :mod:`.kinematics` — the one heading-from-positions rule (simulator and synthetic logs);
- :mod:`.raster` — the drivable-area raster: ``rasterize``, ``pack_bits``, ``drivable_lookup``.
"""

from rectify.geometry.boxes import box_corners, obb_overlap
from rectify.geometry.frames import from_frame, rotate, to_frame, wrap_angle

__all__ = ["box_corners", "from_frame", "obb_overlap", "rotate", "to_frame", "wrap_angle"]
