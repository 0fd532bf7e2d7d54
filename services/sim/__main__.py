import sys

from koi.services.sim.service import main

sys.exit(main())
