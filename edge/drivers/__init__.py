"""Robot-base and camera drivers for the edge processes (pure logic, no Zenoh).

Conventions shared by every driver: ``v`` is forward linear speed in m/s, ``w`` is angular
speed in rad/s, counter-clockwise (left turn) positive, as in ROS REP 103.
"""
