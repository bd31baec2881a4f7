"""What the MPC tracks: references, and how they are built.

- ``trajectory``: `Reference` (state and rotor thrusts on a uniform grid), `TrajectoryError`,
  `reference_from_flat` / `check_feasible`, and the `lemniscate` and `hover` builders.
- ``flatness``: differential flatness, flat outputs -> (x, u).
- ``mission``: mission items -> a reference (`from_mission`, `flown_reference`, `MissionRefOptions`).
- ``plan``: the whole flight as one reference (`flight_plan`: take-off leg, holds, mission).

Import from the modules; this package re-exports nothing.
"""
