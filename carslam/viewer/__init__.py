"""carslam.viewer"""
