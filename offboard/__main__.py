"""`python -m offboard`: the offboard GP-MPC process (offboard/app.py)."""
import os
import sys

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported

from offboard import one_blas_thread  # noqa: E402

one_blas_thread()                        # before numpy is imported: same reference on any machine

# the reference worker first (a light import): its own imports (scipy, 0.5-0.9 s CPU) then run on
# another core while this process imports its own (offboard.reference.worker, docs/performance.md)
from offboard.reference.worker import spawn_if_it_pays  # noqa: E402

# not for --help: a worker started only to be told the process is ending costs a second of CPU
_WORKER = None if {"-h", "--help"} & set(sys.argv[1:]) else spawn_if_it_pays()

from offboard.app import main  # noqa: E402

sys.exit(main(worker=_WORKER))
