"""`python -m sitl`: see sitl/app.py."""
import sys

from .app import main

sys.exit(main())
