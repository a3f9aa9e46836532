"""Test-session set-up: ROS traffic isolated to this machine and a random domain."""

import os
import random

# Before any rclpy import: a random domain per session (0-101, FastDDS's safe range on Linux)
# and localhost-only discovery, unless the caller chose a domain already (scripts/test.sh does).
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(0, 101)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
# the package's FastDDS profile, as every executable uses it (here for in-process nodes too)
from manip_observer.paths import use_package_dds_profile  # noqa: E402
use_package_dds_profile()
