"""carslam.sim"""
