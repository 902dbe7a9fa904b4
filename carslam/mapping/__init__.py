"""carslam.mapping"""
