"""`quadgp offboard`: the offboard GP-MPC process (the same as `python -m offboard`)."""
from offboard.app import DESCRIPTION, configure, run  # noqa: F401  (the subcommand interface)
