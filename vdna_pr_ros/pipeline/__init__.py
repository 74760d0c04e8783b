"""The ROS-free pipeline: traverses of the tools, the live describer and the live pipeline."""
