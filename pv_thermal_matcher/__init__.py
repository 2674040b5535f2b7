"""pv_thermal_matcher: point-and-line matching and aerial triangulation of PV thermal imagery.

``core`` is the pure algorithm (numpy, OpenCV, GTSAM; never rclpy), ``io`` reads and writes bags
and exports, ``sim`` simulates surveys with ground truth and scores runs, ``ros`` is the thin node
layer and ``cli`` holds the console scripts.
"""

__version__ = '0.1.0'
