"""What a road vehicle's observed state can plausibly be: beyond these a value is a fault.

Shared by the observation type (:mod:`~particlepred.smc.observation`, which refuses such
values) and the stream buffer (:mod:`~particlepred.smc.stream`, which refuses jumps no car can
make), so it lives below both.
"""

MAX_COORD_M = 1e7  # m: map coordinates (UTM-like) are far below this; beyond it a value is garbage
MAX_SPEED_MPS = 100.0  # m/s: no road vehicle here; a larger speed is a tracker fault
MAX_SIZE_M = 50.0
