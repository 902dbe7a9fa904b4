"""carslam.io"""
