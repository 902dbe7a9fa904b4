"""carslam.odometry"""
