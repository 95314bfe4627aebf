"""Pure algorithms of wing_inspection: numpy, OpenCV, torch, pycolmap, Open3D. Never imports ROS."""
