import sys

from koi.services.record.recorder import main

sys.exit(main())
