"""salsa_core: the ROS-free LiDAR loop-closure core (odometry, SALSA descriptor, verification, pose graph).

Importing it sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment already sets it, before any
module here loads torch: torch's spinning OpenMP workers make two threads about 30x slower per
SALSA descriptor when the cores are shared (measured with bench/bench_descriptor.py).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
