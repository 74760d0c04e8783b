"""VDNA-PR: sequential visual place recognition from Visual DNA histograms (ROS 2 Jazzy)."""

__version__ = '0.1.0'
