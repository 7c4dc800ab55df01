"""Numerical constants shared by the Gaussian densities (emissions, the exported decoder, the
benchmark peers)."""

import math

LOG_2PI = math.log(2.0 * math.pi)  # log(2 pi): a D-dimensional Gaussian's constant is -D/2 * LOG_2PI
