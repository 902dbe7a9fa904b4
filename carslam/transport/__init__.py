"""carslam.transport"""
