"""sogm: self-supervised spatiotemporal occupancy grid maps for mobile robots."""

__version__ = "0.1.0"
