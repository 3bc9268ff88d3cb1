"""ROS 2 interop: a ROS 2 robot's LaserScan and Odometry in, Twist out, in CDR over Zenoh."""
