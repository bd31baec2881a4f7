"""`python -m offboard`: the offboard GP-MPC process (offboard/app.py)."""
import os
import sys

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported

# the reference worker first (a light import): its own imports (scipy, 0.5-0.9 s CPU) then run on
# another core while this process imports its own (offboard.reference.worker, docs/performance.md)
from offboard.reference.worker import spawn_if_it_pays  # noqa: E402

_WORKER = spawn_if_it_pays()

from offboard.app import main  # noqa: E402

sys.exit(main(worker=_WORKER))
