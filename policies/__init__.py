"""LeRobot policies of deform-wm."""
