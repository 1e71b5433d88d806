"""State estimation: depth visual gyroscope, plane extraction, UKF navigation filter, ICP odometry."""
