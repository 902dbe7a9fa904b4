"""carslam.calibrate"""
