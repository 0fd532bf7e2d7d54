import sys

from koi.services.tracker.service import main

sys.exit(main())
