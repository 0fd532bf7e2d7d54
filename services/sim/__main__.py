import sys

from services.sim.service import main

sys.exit(main())
