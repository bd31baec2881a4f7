"""`python -m offboard`: the offboard GP-MPC process (offboard/app.py)."""
import os
import sys

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported

from offboard.app import main  # noqa: E402

sys.exit(main())
