"""Stand-in of launch_ros (see ../README.md)."""
