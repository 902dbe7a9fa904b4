"""carslam.sensor"""
